"""Scenarios: a TOML file decoded by msgspec into typed structs.

A field given as one number applies to every joint; a list gives one value per joint. A bad
field is a `ScenarioError` that names its path (`$.control.wc`) and what is wrong with it.
"""

from __future__ import annotations

import importlib.resources
import tomllib
from pathlib import Path
from typing import Literal, Sequence

import msgspec
import numpy as np

PerJoint = float | list[float]
Method = Literal["CV", "FD", "OB", "CDL", "PM"]
METHODS: tuple[str, ...] = ("CV", "FD", "OB", "CDL", "PM")


class ScenarioError(ValueError):
    """A scenario that cannot be run, with a message that names the field and the problem."""


class Spec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, frozen=True):
    """Base of every scenario table: unknown fields are errors, not silently ignored."""


class Initial(Spec):
    q: list[float] | None = None  # None: the robot's home pose
    dq: PerJoint = 0.0
    observer: Literal["measured", "zero"] = "measured"  # q̂(0) = q(0), or q̂(0) = 0 as in Section V-A


class Trajectory(Spec):
    """q_d from q_d(0) to `target` (or q_d(0) + `offset`), starting and ending at rest."""

    kind: Literal["quintic", "exponential", "hold"] = "quintic"
    start: Literal["initial", "zero"] = "initial"  # q_d(0) = q(0), or q_d(0) = 0 as in Section V-A
    target: list[float] | None = None
    offset: PerJoint = 0.0
    duration: float = 2.0  # quintic: time to reach the target [s]
    time_constant: PerJoint = 0.5  # exponential: 1/λ of (1 + λt + λ²t²/2)·e^(−λt) [s]


class Disturbance(Spec):
    """External torque τ_d; every kind is bounded per joint by `magnitude` [N·m]."""

    kind: Literal["none", "constant", "step", "sinusoids", "noise"] = "none"
    magnitude: PerJoint = 0.0
    start: float = 0.0  # step: onset time [s]
    frequencies: list[float] = msgspec.field(default_factory=lambda: [0.5, 1.3, 2.9])  # sinusoids [Hz]
    bandwidth: float = 5.0  # noise: low-pass cut-off [Hz]
    seed: int = 0


class Sensors(Spec):
    encoder_resolution: float = 0.0  # rad per count; 0: exact positions
    tachometer_noise: PerJoint = 0.0  # standard deviation of the measured q̇ [rad/s]
    seed: int = 0


class Mismatch(Spec):
    """How the simulated robot differs from the controller's nominal model."""

    inertia_scale: PerJoint = 1.0  # per link: mass and inertia of the true robot / nominal
    payload_mass: float = 0.0  # point mass on the last link [kg]
    payload_com: list[float] = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])  # in the last link's frame [m]
    viscous: PerJoint = 0.0  # [N·m·s/rad]
    coulomb: PerJoint = 0.0  # [N·m]
    coulomb_smoothing: float = 0.01  # velocity scale of tanh(q̇/ε) [rad/s]


class Control(Spec):
    """Method and gains. K and L come from (ω_c, ω_o) by (21), (22) unless given explicitly."""

    method: Method = "PM"
    wc: PerJoint = 10.0
    wo: PerJoint = 30.0
    lpsi: PerJoint = 21600.0
    kp: PerJoint | None = None
    kv: PerJoint | None = None
    lp: PerJoint | None = None
    lv: PerJoint | None = None
    fd_cutoff: float = 100.0  # FD's low-pass cut-off [Hz] (libfranka's default)
    cdl_gamma: PerJoint | None = None  # CDL's Q(s) = γ/p(s); None: γ = L_ψ (PM-equivalent)
    discretisation: Literal["exact", "euler"] = "exact"
    allow_unstable: bool = False  # run even if the sampled closed loop is unstable


class Clock(Spec):
    mode: Literal["lockstep", "realtime"] = "lockstep"
    rate: float = 1000.0  # [Hz]
    delay: int = 0  # lockstep: ticks between Torque k and its application; realtime is always 1


class Gateway(Spec):
    torque_limit: PerJoint | None = None  # None: the URDF's effort limits [N·m]
    torque_rate_limit: float = 1000.0  # [N·m/s]; 0 disables (libfranka uses 1000)
    watchdog_misses: int = 20  # consecutive deadline misses before the safe state
    watchdog_timeout: float = 0.1  # no valid torque for this long [s] before the safe state
    safe_damping: PerJoint = 1.0  # joint damping of the safe state [N·m·s/rad]


class Plant(Spec):
    engine: Literal["pinocchio", "mujoco"] = "pinocchio"  # mujoco: an independent engine, its own friction
    substeps: int | None = None  # steps per tick; None: the engine's (Pinocchio 1, halved where needed; MuJoCo 4 RK4)


class Scenario(Spec):
    name: str = "custom"
    description: str = ""
    robot: str = "two-link"
    duration: float = 5.0  # [s]
    steady_window: float = 1.0  # steady-state error: mean |e| over the last this many seconds
    initial: Initial = Initial()
    trajectory: Trajectory = Trajectory()
    disturbance: Disturbance = Disturbance()
    sensors: Sensors = Sensors()
    mismatch: Mismatch = Mismatch()
    control: Control = Control()
    clock: Clock = Clock()
    gateway: Gateway = Gateway()
    plant: Plant = Plant()

    @property
    def period(self) -> float:
        return 1.0 / self.clock.rate

    @property
    def steps(self) -> int:
        return int(round(self.duration * self.clock.rate))

    @property
    def delay(self) -> int:
        return 1 if self.clock.mode == "realtime" else self.clock.delay


def per_joint(value: PerJoint, dof: int, path: str) -> np.ndarray:
    """One value per joint from a scalar or a list, or a ScenarioError naming `path`."""
    array = np.atleast_1d(np.asarray(value, dtype=float))
    if array.size == 1:
        return np.full(dof, float(array[0]))
    if array.size != dof:
        raise ScenarioError(f"{path}: expected 1 or {dof} values (one per joint), got {array.size}")
    return array


def builtin_names() -> list[str]:
    files = importlib.resources.files("scenarios")
    return sorted(p.name.removesuffix(".toml") for p in files.iterdir() if p.name.endswith(".toml"))


def _read(source: str) -> tuple[str, dict]:
    path = Path(source)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ScenarioError(f"{source}: no such scenario file")
        text = path.read_text()
    elif source in builtin_names():
        text = importlib.resources.files("scenarios").joinpath(f"{source}.toml").read_text()
    else:
        raise ScenarioError(f"unknown scenario {source!r}: built-ins are {', '.join(builtin_names())}")
    try:
        return source, tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{source}: not valid TOML: {err}") from None


def parse_value(text: str) -> object:
    """A command-line value as TOML (numbers, lists, booleans), else as a plain string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_override(table: dict, assignment: str) -> None:
    """Set `a.b.c=value` in a nested dict, creating tables on the way."""
    key, sep, text = assignment.partition("=")
    if not sep or not key.strip():
        raise ScenarioError(f"--set {assignment!r}: expected FIELD=VALUE, e.g. disturbance.kind=step")
    *parents, leaf = key.strip().split(".")
    node = table
    for part in parents:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ScenarioError(f"--set {assignment!r}: {part!r} is not a table")
        node = child
    node[leaf] = parse_value(text.strip())


def from_dict(table: dict, source: str = "scenario") -> Scenario:
    try:
        return msgspec.convert(table, Scenario)
    except msgspec.ValidationError as err:
        raise ScenarioError(f"{source}: {err}") from None


def load_scenario(source: str, overrides: Sequence[str] = ()) -> Scenario:
    """A built-in scenario by name, or a TOML file by path, with `FIELD=VALUE` overrides applied."""
    name, table = _read(source)
    for assignment in overrides:
        apply_override(table, assignment)
    return from_dict(table, name)


def to_json(scenario: Scenario) -> bytes:
    return msgspec.json.encode(scenario)


def from_json(payload: bytes | str) -> Scenario:
    return msgspec.json.decode(payload, type=Scenario)


def to_dict(scenario: Scenario) -> dict:
    return msgspec.to_builtins(scenario)
