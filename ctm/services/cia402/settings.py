"""The CiA 402 drive's settings (`[plant.options]`) and the unit conversions they define.

The drive and the emulated servos read the same table, so that both ends of the bus agree on
node ids and scaling. A servo speaks of its motor: 0x6064 in encoder increments of the motor,
0x606C in increments per second, rpm or 0.1 rpm of the motor, 0x6071 / 0x6077 / 0x6072 in per
mille of the motor's rated torque 0x6076 (mN·m). The joint is behind a gear of `gear_ratio`
motor revolutions per joint revolution, turns the servo's way or the other (`polarity`), and is
at `position_offset` where the encoder reads 0:

    q = polarity · 0x6064 / (increments_per_revolution · gear_ratio / 2π) + position_offset
    τ_joint = polarity · 0x6071 / 1000 · 0x6076 · gear_ratio
"""

from __future__ import annotations

import math
import re
from typing import Literal, get_args, get_type_hints

import canopen
import msgspec
import numpy as np

from ctm.common.scenario import PerJoint, Scenario, ScenarioError, per_joint

INT16 = (-(2**15), 2**15 - 1)
INT32 = (-(2**31), 2**31 - 1)
PER_MILLE_MAX = INT16[1] / 1000  # the largest torque 0x6071 expresses, in rated torques
# 0x606C's units per rad/s of the motor, by `velocity_unit` (increments/s: the encoder's resolution)
VELOCITY_UNITS = {"rpm": 60 / (2 * math.pi), "0.1 rpm": 600 / (2 * math.pi)}
# How long canopen's notifier thread waits on a quiet bus before it looks whether to stop (its
# default, 1 s, is how long disconnect() then takes); a frame wakes it at once either way.
NOTIFIER_CYCLE_S = 0.1


class Options(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, frozen=True):
    interface: str = "udp_multicast"  # a python-can interface: udp_multicast, socketcan, pcan, …
    channel: str = "239.74.163.2"  # udp_multicast's group (python-can's DEFAULT_GROUP_IPv4), or can0 …
    port: int | None = None  # udp_multicast's UDP port (None: python-can's 43113)
    bitrate: int | None = None  # for interfaces that set it themselves (pcan, kvaser, …); socketcan's is the link's
    node_ids: list[int] | None = None  # one per joint, in the robot's joint order (None: 1 … dof)
    # The units (see the module's docstring), per joint or one for all.
    gear_ratio: PerJoint = 1.0  # motor revolutions per joint revolution
    increments_per_revolution: PerJoint = 2**20  # of the motor encoder (0x6064): 2¹⁷ … 2²⁴ are common
    velocity_unit: Literal["increments/s", "rpm", "0.1 rpm"] = "increments/s"  # of 0x606C, of the motor
    polarity: PerJoint = 1  # 1: the joint turns the servo's positive way; −1: the other way
    position_offset: PerJoint = 0.0  # the joint's angle where 0x6064 reads 0 [rad]
    # What each servo's 0x6076, its motor's rated torque, must say [N·m]; None: the drive takes the
    # servo's, and the emulated servo reports torque limit / (32.767 · gear), so that 0x6071 spans the limit.
    rated_torque: PerJoint | None = None
    # Before tick 0: |measured q − initial.q| within this [rad] (where the scenario sets initial.q).
    start_tolerance: float = 0.05
    fault_reset: bool = False  # reset a servo found in FAULT at power-on (else the run is refused, naming it)
    sync_timeout: float = 0.05  # SYNC → every TPDO of the cycle [s], else the run stops naming the node
    sync_watchdog: float | None = None  # the servos' own SYNC watchdog as commissioned [s]: sync_timeout must be below
    master_heartbeat: float | None = 0.1  # the servos' 0x1016 consumer time of the drive's heartbeat [s] (None: not set)
    abort_connection: Literal[0, 1, 2, 3] | None = 3  # 0x6007 written: 1 fault, 2 disable voltage, 3 quick stop
    enable_timeout: float = 0.5  # enable operation → OPERATION ENABLED [s] (a real servo releases its brake)
    stop_timeout: float = 2.0  # the end's controlled stop → each servo at rest and switched off [s]
    standstill: float = 0.1  # |q̇| below which a joint is at rest [rad/s] (a held joint still yields to disturbances)


class Scaling(msgspec.Struct, frozen=True):
    """Each joint's conversions between the servo's units and the joint's (arrays, one value per joint)."""

    counts_per_rad: np.ndarray  # 0x6064 increments per joint rad
    velocity_per_rad_s: np.ndarray  # 0x606C units per joint rad/s
    gear: np.ndarray
    polarity: np.ndarray
    offset: np.ndarray

    def q(self, increments: list[int]) -> np.ndarray:
        return self.polarity * np.asarray(increments, dtype=float) / self.counts_per_rad + self.offset

    def dq(self, units: list[int]) -> np.ndarray:
        return self.polarity * np.asarray(units, dtype=float) / self.velocity_per_rad_s

    def increments(self, q: np.ndarray) -> list[int]:
        """q [rad] → 0x6064 (an emulated servo's encoder)."""
        return _int32((np.asarray(q) - self.offset) * self.polarity * self.counts_per_rad)

    def velocity_units(self, dq: np.ndarray) -> list[int]:
        return _int32(np.asarray(dq) * self.polarity * self.velocity_per_rad_s)

    def per_mille(self, tau: np.ndarray, rated: np.ndarray) -> list[int]:
        """Joint torque [N·m] → 0x6071: per mille of the motor's rated torque, rounded, within INT16."""
        return to_per_mille(self.polarity * np.asarray(tau) / self.gear, rated)

    def torque(self, per_mille: list[int] | np.ndarray, rated: np.ndarray) -> np.ndarray:
        """0x6071 / 0x6077 → joint torque [N·m]."""
        return self.polarity * np.asarray(per_mille, dtype=float) * rated * self.gear / 1000


class Settings(msgspec.Struct, frozen=True):
    """The options, checked and expanded to one value per joint."""

    options: Options
    node_ids: list[int]
    scaling: Scaling
    rated_torque: np.ndarray | None


def _named(err: msgspec.ValidationError) -> str:
    """msgspec's message with the option's path: `plant.options.port: Expected …`."""
    text = str(err)
    if unknown := re.search(r"unknown field `(.+?)`", text):
        return f"plant.options.{unknown[1]}: unknown option; the options are {', '.join(Options.__struct_fields__)}"
    what, _, where = text.partition(" - at `$")
    field = where.rstrip("`").lstrip(".")
    if what.startswith("Invalid enum value") and field in Options.__annotations__:
        allowed = get_args(get_type_hints(Options)[field])
        what += f": one of {', '.join(repr(value) for value in get_args(allowed[0]) or allowed if value is not None)}"
    return f"plant.options{where.rstrip('`')}: {what}"


def _scaling(options: Options, dof: int) -> Scaling:
    joint = {name: per_joint(getattr(options, name), dof, f"plant.options.{name}")
             for name in ("gear_ratio", "increments_per_revolution", "polarity", "position_offset")}
    for name in ("gear_ratio", "increments_per_revolution"):
        if not np.all(joint[name] > 0):
            raise ScenarioError(f"plant.options.{name}: must be positive, got {joint[name].tolist()}")
    if not np.all(np.isin(joint["polarity"], (1, -1))):
        raise ScenarioError(f"plant.options.polarity: 1 or -1 per joint, got {joint['polarity'].tolist()}")
    gear = joint["gear_ratio"]
    counts = joint["increments_per_revolution"] * gear / (2 * math.pi)
    unit = VELOCITY_UNITS.get(options.velocity_unit)
    velocity = counts if unit is None else unit * gear
    return Scaling(counts, velocity, gear, joint["polarity"], joint["position_offset"])


def settings_of(scenario: Scenario, dof: int) -> Settings:
    """The scenario's `[plant.options]` for a robot of `dof` joints, or a ScenarioError naming the option."""
    try:
        options = msgspec.convert(scenario.plant.options, Options)
    except msgspec.ValidationError as err:
        raise ScenarioError(_named(err)) from None
    ids = options.node_ids or list(range(1, dof + 1))
    if len(ids) != dof or len(set(ids)) != dof or not all(1 <= i <= 127 for i in ids):
        raise ScenarioError(f"plant.options.node_ids: expected {dof} distinct node ids in 1…127, got {ids}")
    rated = None if options.rated_torque is None else per_joint(options.rated_torque, dof, "plant.options.rated_torque")
    if rated is not None and not np.all(rated > 0):
        raise ScenarioError(f"plant.options.rated_torque: must be positive, got {rated.tolist()}")
    for name in ("sync_timeout", "enable_timeout", "stop_timeout", "standstill", "start_tolerance", "sync_watchdog",
                 "master_heartbeat"):
        if getattr(options, name) is not None and getattr(options, name) <= 0:
            raise ScenarioError(f"plant.options.{name}: must be positive, got {getattr(options, name)}")
    if options.sync_watchdog is not None and options.sync_timeout >= options.sync_watchdog:
        raise ScenarioError(f"plant.options.sync_timeout: {options.sync_timeout:g} s is not below the servos' SYNC "
                            f"watchdog (plant.options.sync_watchdog = {options.sync_watchdog:g} s): one silent node "
                            "would fault the healthy ones before the drive named it")
    return Settings(options, ids, _scaling(options, dof), rated)


def new_network() -> canopen.Network:
    network = canopen.Network()
    network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
    return network


def bus_kwargs(options: Options, can_filters: list[dict]) -> dict:
    """The python-can Bus arguments of the options, with the COB-ID filters of one end of the bus."""
    extra = {key: getattr(options, key) for key in ("port", "bitrate") if getattr(options, key) is not None}
    return {"interface": options.interface, "channel": options.channel, "can_filters": can_filters, **extra}


def default_rated_torque(torque_limit: np.ndarray, gear: np.ndarray | float = 1.0) -> np.ndarray:
    """The motor's rated torque [N·m, whole mN·m] whose 32767 ‰ through `gear` just covers `torque_limit`."""
    return np.ceil(torque_limit / gear * 1000 / PER_MILLE_MAX) / 1000


def _int32(values: np.ndarray) -> list[int]:
    return np.clip(np.round(values), *INT32).astype(np.int64).tolist()


def to_per_mille(tau: np.ndarray, rated: np.ndarray) -> list[int]:
    """Motor torque [N·m] → per mille of the rated torque, rounded, within INT16."""
    return np.clip(np.round(np.asarray(tau) / rated * 1000), *INT16).astype(np.int64).tolist()
