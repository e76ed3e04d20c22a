"""Scenarios: a TOML file decoded by msgspec into typed structs.

A field given as one number applies to every joint; a list gives one value per joint. Every
number has its rule in its type (finite; positive; at least one tick …), so that msgspec checks
the whole scenario when it is decoded: a bad field is a `ScenarioError` that names its path
(`$.control.wc`) and the rule, before anything runs.
"""

from __future__ import annotations

import hashlib
import importlib.resources
import sys
import tomllib
from pathlib import Path
from typing import Annotated, Literal, Sequence, get_args

import msgspec
import numpy as np
from msgspec import Meta

from ctm.common.identified import IdentifiedModel, ModelError, read_model

# msgspec has no "finite" constraint: bounding by the largest float refuses inf, and NaN fails
# every comparison, so it is refused by any bound.
_BIG = sys.float_info.max
MAX_FILE_BYTES = 1_000_000  # a scenario is a page of TOML; anything this large is another file
Finite = Annotated[float, Meta(ge=-_BIG, le=_BIG)]
Positive = Annotated[float, Meta(gt=0.0, le=_BIG)]
NonNegative = Annotated[float, Meta(ge=0.0, le=_BIG)]
PerJoint = Finite | list[Finite]
MAX_TICKS = 10**7  # a run's disturbance table is held in memory (and its log on disk): 2.8 hours at 1 kHz
PositivePerJoint = Positive | list[Positive]
NonNegativePerJoint = NonNegative | list[NonNegative]
Method = Literal["CV", "FD", "OB", "CDL", "PM"]
METHODS: tuple[str, ...] = get_args(Method)  # the one list of the methods


class ScenarioError(ValueError):
    """A scenario that cannot be run, with a message that names the field and the problem."""


class ScenarioMismatch(ScenarioError):
    """Services of one run hold different scenarios; the message names the fields that differ."""


class Spec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, frozen=True):
    """Base of every scenario table: unknown fields are errors, not silently ignored."""


class Initial(Spec):
    q: list[Finite] | None = None  # None: the robot's home pose
    dq: PerJoint = 0.0
    observer: Literal["measured", "zero"] = "measured"  # q̂(0) = q(0), or q̂(0) = 0 as in Section V-A


class Trajectory(Spec):
    """q_d from q_d(0) to `target` (or q_d(0) + `offset`), starting and ending at rest; or, for an
    identification run, q_d(0) + a finite Fourier series per joint of `period` (`ctm excite` designs one)."""

    kind: Literal["quintic", "exponential", "hold", "fourier"] = "quintic"
    start: Literal["initial", "zero"] = "initial"  # q_d(0) = q(0), or q_d(0) = 0 as in Section V-A
    target: list[Finite] | None = None
    offset: PerJoint = 0.0
    duration: Positive = 2.0  # quintic: time to reach the target [s]
    time_constant: PositivePerJoint = 0.5  # exponential: 1/λ of (1 + λt + λ²t²/2)·e^(−λt) [s]
    # fourier: q_d − q_d(0) = Σ_l sine[j][l−1]·sin(lωt) + cosine[j][l−1]·(cos(lωt) − 1), ω = 2π/period [rad]
    period: Positive = 10.0  # [s]
    sine: list[list[Finite]] | None = None  # per joint, per harmonic
    cosine: list[list[Finite]] | None = None


class Disturbance(Spec):
    """External torque τ_d; every kind is bounded per joint by `magnitude` [N·m]."""

    kind: Literal["none", "constant", "step", "sinusoids", "noise"] = "none"
    magnitude: NonNegativePerJoint = 0.0
    start: NonNegative = 0.0  # step: onset time [s]
    frequencies: Annotated[list[Positive], Meta(min_length=1)] = msgspec.field(
        default_factory=lambda: [0.5, 1.3, 2.9])  # sinusoids [Hz]
    bandwidth: Positive = 5.0  # noise: low-pass cut-off [Hz]
    seed: Annotated[int, Meta(ge=0)] = 0  # NumPy's generators take no negative seed


class Sensors(Spec):
    encoder_resolution: NonNegative = 0.0  # rad per count; 0: exact positions
    tachometer_noise: NonNegativePerJoint = 0.0  # standard deviation of the measured q̇ [rad/s]
    seed: Annotated[int, Meta(ge=0)] = 0  # NumPy's generators take no negative seed


class Mismatch(Spec):
    """How the simulated robot differs from the controller's nominal model."""

    inertia_scale: PositivePerJoint = 1.0  # per link: mass and inertia of the true robot / nominal
    payload_mass: NonNegative = 0.0  # point mass on the last link [kg]
    payload_com: Annotated[list[Finite], Meta(min_length=3, max_length=3)] = msgspec.field(
        default_factory=lambda: [0.0, 0.0, 0.0])  # in the last link's frame [m]
    viscous: NonNegativePerJoint = 0.0  # [N·m·s/rad]
    coulomb: NonNegativePerJoint = 0.0  # [N·m]
    coulomb_smoothing: Positive = 0.01  # velocity scale of tanh(q̇/ε) [rad/s]


class Control(Spec):
    """Method and gains. K and L come from (ω_c, ω_o) by (21), (22) unless given explicitly."""

    method: Method = "PM"
    wc: PositivePerJoint = 10.0
    wo: PositivePerJoint = 30.0
    lpsi: PositivePerJoint = 21600.0
    kp: PositivePerJoint | None = None
    kv: PositivePerJoint | None = None
    lp: PositivePerJoint | None = None
    lv: PositivePerJoint | None = None
    fd_cutoff: Positive = 100.0  # FD's low-pass cut-off [Hz] (libfranka's default)
    cdl_gamma: PositivePerJoint | None = None  # CDL's Q(s) = γ/p(s); None: γ = L_ψ (PM-equivalent)
    discretisation: Literal["exact", "euler"] = "exact"
    allow_unstable: bool = False  # run even if the sampled closed loop is unstable
    # The controller's model (`ctm identify` writes one; in a file, `control.model = "model.toml"`, read when
    # the scenario is loaded and carried in it): its CTM cancels these dynamics, the plant keeps its own.
    model: IdentifiedModel | None = None


class Clock(Spec):
    mode: Literal["lockstep", "realtime"] = "lockstep"
    rate: Annotated[float, Meta(gt=0.0, le=100_000.0)] = 1000.0  # [Hz]
    # lockstep: ticks between Torque k and its application (the gain check's matrices grow with it);
    # realtime is always 1
    delay: Annotated[int, Meta(ge=0, le=100)] = 0
    allow_long: bool = False  # run even a scenario whose ticks take more than a GB of memory before tick 0


class Gateway(Spec):
    torque_limit: NonNegativePerJoint | None = None  # None: the drive's limits (a simulator: the URDF's) [N·m]
    torque_rate_limit: NonNegative = 1000.0  # [N·m/s]; 0 disables (libfranka uses 1000)
    watchdog_misses: Annotated[int, Meta(ge=1)] = 20  # consecutive deadline misses before the safe state
    watchdog_timeout: Positive = 0.1  # no valid torque for this long [s] before the safe state


class Plant(Spec):
    """What sits behind the gateway: a drive (`ctm drives` lists them) and its own settings."""

    drive: str = "pinocchio"  # a registered name (pinocchio, mujoco, cia402, …) or module:Class
    # The simulators' steps per tick, at most 100 (each costs as much as a tick); None: the engine's
    # own (Pinocchio: 1, halved where its error estimate asks; MuJoCo: 4 RK4 steps).
    substeps: Annotated[int, Meta(ge=1, le=100)] | None = None
    # The simulators' safe state, a position hold as a drive's quick stop holds: gravity compensation
    # + safe_stiffness × (where the hold began − q) − safe_damping × q̇.
    safe_stiffness: NonNegativePerJoint = 100.0  # [N·m/rad]
    safe_damping: NonNegativePerJoint = 2.0  # [N·m·s/rad]
    options: dict[str, object] = {}  # the drive's own settings (a CAN channel, node ids, …), checked by it


class OutcomeLimits(Spec):
    """Above these, a run that went to its end is `degraded` rather than `ok` (common/outcome.py)."""

    max_miss_share: NonNegative = 0.01  # deadline misses per tick
    max_clamp_share: NonNegative = 0.01  # Torques applied clamped, per tick
    max_rejected: Annotated[int, Meta(ge=0)] = 0  # Torques rejected (malformed) or forged


class Scenario(Spec):
    name: Annotated[str, Meta(min_length=1, max_length=100)] = "custom"  # names its logs and run ids
    description: str = ""
    robot: str = "two-link"
    duration: Positive = 5.0  # [s]
    steady_window: Positive = 1.0  # steady-state error: mean |e| over the last this many seconds
    initial: Initial = Initial()
    trajectory: Trajectory = Trajectory()
    disturbance: Disturbance = Disturbance()
    sensors: Sensors = Sensors()
    mismatch: Mismatch = Mismatch()
    control: Control = Control()
    clock: Clock = Clock()
    gateway: Gateway = Gateway()
    plant: Plant = Plant()
    outcome: OutcomeLimits = OutcomeLimits()

    def __post_init__(self) -> None:
        if not 1 <= self.duration * self.clock.rate <= MAX_TICKS:
            raise ValueError(f"duration × clock.rate must give between 1 and {MAX_TICKS:.0e} ticks, got "
                             f"{self.duration} s × {self.clock.rate} Hz")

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
    files = importlib.resources.files("ctm.scenarios")
    return sorted(p.name.removesuffix(".toml") for p in files.iterdir() if p.name.endswith(".toml"))


def _read(source: str) -> tuple[str, dict]:
    path = Path(source)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ScenarioError(f"{source}: no such scenario file")
        text = _text_of(path)
    elif source in builtin_names():
        text = importlib.resources.files("ctm.scenarios").joinpath(f"{source}.toml").read_text()
    else:
        raise ScenarioError(f"unknown scenario {source!r}: built-ins are {', '.join(builtin_names())}")
    try:
        return source, tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{source}: not valid TOML: {err}") from None
    except RecursionError:
        raise ScenarioError(f"{source}: not a scenario: its tables or arrays are nested too deep to read") from None


def _text_of(path: Path) -> str:
    if path.stat().st_size > MAX_FILE_BYTES:
        raise ScenarioError(f"{path}: {path.stat().st_size} bytes is not a scenario (at most {MAX_FILE_BYTES})")
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise ScenarioError(f"{path}: not UTF-8 text (TOML files are UTF-8): byte {err.start} is "
                            f"{path.read_bytes()[err.start:err.start + 1]!r}") from None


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
        raise ScenarioError(f"{source}: {readable(str(err))}") from None


def readable(message: str) -> str:
    """msgspec's message, with the bound that stands for "finite" said in words."""
    for bound in (f">= {-_BIG}", f"<= {_BIG}"):
        message = message.replace(f"Expected `float` {bound}", "Expected a finite number")
    return message


def load_table(source: str, overrides: Sequence[str] = ()) -> tuple[str, dict]:
    """The TOML table of a built-in scenario or a file, with `FIELD=VALUE` overrides applied."""
    name, table = _read(source)
    for assignment in overrides:
        apply_override(table, assignment)
    return name, table


def load_scenario(source: str, overrides: Sequence[str] = ()) -> Scenario:
    """A built-in scenario by name, or a TOML file by path, with `FIELD=VALUE` overrides applied."""
    name, table = load_table(source, overrides)
    resolve_model(table, source)
    # Where a run goes (`[deploy]`, common/agents.py) is not what it is: not part of the scenario,
    # nor of its hash, so the same experiment placed anywhere is the same experiment.
    table.pop("deploy", None)
    return from_dict(table, name)


def resolve_model(table: dict, source: str) -> None:
    """Put the model file that `control.model` names into the table: a path as given, else beside the scenario."""
    control = table.get("control")
    if not isinstance(control, dict) or not isinstance(control.get("model"), str):
        return
    path = Path(control["model"])
    if not path.is_absolute() and not path.exists() and Path(source).suffix == ".toml":
        path = Path(source).parent / path
    try:
        control["model"] = msgspec.to_builtins(read_model(path))
    except ModelError as err:
        raise ScenarioError(f"control.model: {err}") from None


def to_json(scenario: Scenario) -> bytes:
    return msgspec.json.encode(scenario)


def from_json(payload: bytes | str) -> Scenario:
    return msgspec.json.decode(payload, type=Scenario)


def to_dict(scenario: Scenario) -> dict:
    return msgspec.to_builtins(scenario)


def scenario_hash(scenario: Scenario) -> str:
    """A fingerprint of the resolved scenario: every field, defaults included."""
    return hashlib.sha256(to_json(scenario)).hexdigest()[:12]


def differences(ours: Scenario, theirs: Scenario, path: str = "$") -> list[tuple[str, object, object]]:
    """(field path, our value, their value) of every leaf in which two scenarios differ, in field order."""
    return _differences(to_dict(ours), to_dict(theirs), path)


def _differences(ours: object, theirs: object, path: str) -> list[tuple[str, object, object]]:
    if isinstance(ours, dict) and isinstance(theirs, dict):
        found = []
        for name in dict.fromkeys([*ours, *theirs]):
            found += _differences(ours.get(name), theirs.get(name), f"{path}.{name}")
        return found
    return [] if ours == theirs else [(path, ours, theirs)]
