"""The CiA 402 drive's settings (`[plant.options]`) and the unit conversions they define.

The drive and the emulated servos read the same table, so that both ends of the bus agree on
node ids and scaling. Positions and velocities travel as INT32 increments (0x6064, 0x606C), the
target torque as INT16 per mille of the servo's rated torque (0x6071, 0x6076 in mN·m).
"""

from __future__ import annotations

import math
import re

import canopen
import msgspec
import numpy as np

from ctm.common.scenario import PerJoint, Scenario, ScenarioError, per_joint

COUNTS_PER_RAD = 2**20 / (2 * math.pi)  # a 20-bit encoder on the joint
INT16 = (-(2**15), 2**15 - 1)
INT32 = (-(2**31), 2**31 - 1)
PER_MILLE_MAX = INT16[1] / 1000  # the largest torque 0x6071 expresses, in rated torques
# How long canopen's notifier thread waits on a quiet bus before it looks whether to stop (its
# default, 1 s, is how long disconnect() then takes); a frame wakes it at once either way.
NOTIFIER_CYCLE_S = 0.1


class Options(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, frozen=True):
    interface: str = "udp_multicast"  # a python-can interface: udp_multicast, socketcan, pcan, …
    channel: str = "239.74.163.2"  # udp_multicast's group (python-can's DEFAULT_GROUP_IPv4), or can0 …
    port: int | None = None  # udp_multicast's UDP port (None: python-can's 43113)
    bitrate: int | None = None  # for interfaces that set it themselves (pcan, kvaser, …); socketcan's is the link's
    node_ids: list[int] | None = None  # one per joint, in the robot's joint order (None: 1 … dof)
    counts_per_rad: PerJoint = COUNTS_PER_RAD  # 0x6064 increments per rad
    velocity_per_rad_s: PerJoint = COUNTS_PER_RAD  # 0x606C units per rad/s (increments per second)
    # What each servo's 0x6076 must say [N·m]; None: the drive takes the servo's, and the emulated
    # servo reports the torque limit / 32.767, so that 0x6071's INT16 range spans the limit.
    rated_torque: PerJoint | None = None
    sync_timeout: float = 0.1  # SYNC → every TPDO of the cycle [s], else the run stops naming the node
    enable_timeout: float = 0.5  # enable operation → OPERATION ENABLED [s] (a real servo releases its brake)


class Settings(msgspec.Struct, frozen=True):
    """The options, checked and expanded to one value per joint."""

    options: Options
    node_ids: list[int]
    counts_per_rad: np.ndarray
    velocity_per_rad_s: np.ndarray
    rated_torque: np.ndarray | None


def _named(err: msgspec.ValidationError) -> str:
    """msgspec's message with the option's path: `plant.options.port: Expected …`."""
    text = str(err)
    if unknown := re.search(r"unknown field `(.+?)`", text):
        return f"plant.options.{unknown[1]}: unknown option; the options are {', '.join(Options.__struct_fields__)}"
    what, _, where = text.partition(" - at `$")
    return f"plant.options{where.rstrip('`')}: {what}"


def settings_of(scenario: Scenario, dof: int) -> Settings:
    """The scenario's `[plant.options]` for a robot of `dof` joints, or a ScenarioError naming the option."""
    try:
        options = msgspec.convert(scenario.plant.options, Options)
    except msgspec.ValidationError as err:
        raise ScenarioError(_named(err)) from None
    ids = options.node_ids or list(range(1, dof + 1))
    if len(ids) != dof or len(set(ids)) != dof or not all(1 <= i <= 127 for i in ids):
        raise ScenarioError(f"plant.options.node_ids: expected {dof} distinct node ids in 1…127, got {ids}")
    scales = {name: per_joint(getattr(options, name), dof, f"plant.options.{name}")
              for name in ("counts_per_rad", "velocity_per_rad_s")}
    rated = None if options.rated_torque is None else per_joint(options.rated_torque, dof, "plant.options.rated_torque")
    for name, values in (*scales.items(), ("rated_torque", rated)):
        if values is not None and not np.all(values > 0):
            raise ScenarioError(f"plant.options.{name}: must be positive, got {values.tolist()}")
    for name in ("sync_timeout", "enable_timeout"):
        if getattr(options, name) <= 0:
            raise ScenarioError(f"plant.options.{name}: must be positive, got {getattr(options, name)}")
    return Settings(options, ids, scales["counts_per_rad"], scales["velocity_per_rad_s"], rated)


def new_network() -> canopen.Network:
    network = canopen.Network()
    network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
    return network


def bus_kwargs(options: Options, can_filters: list[dict]) -> dict:
    """The python-can Bus arguments of the options, with the COB-ID filters of one end of the bus."""
    extra = {key: getattr(options, key) for key in ("port", "bitrate") if getattr(options, key) is not None}
    return {"interface": options.interface, "channel": options.channel, "can_filters": can_filters, **extra}


def default_rated_torque(torque_limit: np.ndarray) -> np.ndarray:
    """The rated torque [N·m, whole mN·m] whose 32767 ‰ just covers `torque_limit`."""
    return np.ceil(torque_limit * 1000 / PER_MILLE_MAX) / 1000


def to_increments(value: float, per_unit: float) -> int:
    """rad or rad/s → INT32 increments, rounded (an emulated servo's encoder, one joint)."""
    return max(INT32[0], min(INT32[1], round(value * per_unit)))


def from_increments(increments: list[int], per_unit: np.ndarray) -> np.ndarray:
    return np.asarray(increments, dtype=float) / per_unit


def to_per_mille(tau: np.ndarray, rated: np.ndarray) -> list[int]:
    """N·m → 0x6071: per mille of the rated torque, rounded, within INT16."""
    return np.clip(np.round(np.asarray(tau) / rated * 1000), *INT16).astype(np.int64).tolist()


def from_per_mille(per_mille: int, rated: float) -> float:
    """0x6071 → N·m (an emulated servo, one joint)."""
    return per_mille * rated / 1000
