"""A run's result: its metrics per joint, its outcome and why, the gateway's counts, its timing and
where it came from.

One Struct, like the wire's messages: `ctm run --json` and `ctm evaluate --json` print it, a
campaign's results.csv flattens it, the tables and `ctm bench` read it, and `ctm schema` exports its
JSON Schema (`result.json`) beside the messages'. Each figure has one name: a run's deadline misses
are `gateway.missed`, its watchdog trips `gateway.watchdog`.
"""

from __future__ import annotations

from typing import Any, Literal

import msgspec

Outcome = Literal["ok", "degraded", "safe-state", "aborted"]


class Part(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """Base of the result's Structs: every field in the JSON, unknown fields refused."""


class GatewayCounts(Part):
    """What the plant's gateway counted over the run (its end or aborted Event)."""

    missed: int = 0  # deadline misses: ticks whose Torque was not there in time
    max_consecutive_misses: int = 0
    rejected: int = 0  # malformed Torques
    forged: int = 0  # Torques whose authenticator failed
    replayed: int = 0  # Torques not newer than the last one taken from their sender (a replay)
    clamped: int = 0  # Torques applied clamped to the torque or torque-rate limit
    watchdog: int = 0  # watchdog trips into the safe state
    rearmed: int = 0
    late: int = 0  # Torques that came after their tick was over
    overrun: int = 0  # ticks the realtime plant itself started more than half a period late


class RoundTrip(Part):
    """State out to Torque back at the plant, over the ticks that had one [µs]."""

    p50: float
    p99: float
    max: float


class Closing(Part):
    """The plant's closing Event: `end` or `aborted`, at which tick, and why."""

    kind: str
    seq: int | None = None
    detail: str | None = None


class Departure(Part):
    """How far the controller's q_d departed from the scenario's reference, and where first worst."""

    max_rad: float
    tick: int


class ModelUsed(Part):
    """The identified model the controller ran on (`control.model`, written by `ctm identify`)."""

    robot: str
    source: str  # the run id of the log it was identified from
    condition: float  # of its base regressor


class CpuUse(Part):
    """The CPU time one service used over its run [s], as the launcher sampled it from outside."""

    total_s: float
    pools: dict[str, float]  # its threads' CPU seconds by pool: `main` (the service's loop) and Zenoh's by name
    cpus: list[int] = []  # the processors its loop was allowed to run on (empty: not known)


class RunResult(Part, omit_defaults=True):
    """One run, evaluated from its log (or, for `--inproc`, from its trace). What a run does not
    have (a log, a round trip, a failure) is left out of its JSON."""

    scenario: str
    method: str
    mode: Literal["lockstep", "realtime"]
    steps: int  # ticks in the log
    rms_tracking_error: list[float]  # [rad], per joint
    steady_state_error: list[float]  # [rad]: mean |e| over the last steady_window seconds
    max_tracking_error: list[float]  # [rad]
    rms_velocity_estimation_error: list[float] | None  # [rad/s]; None without ground truth (see `absent`)
    rms_torque: list[float]  # [N·m]
    gateway: GatewayCounts
    outcome: Outcome
    reason: str  # empty when ok
    closing: Closing | None  # None: the log has no closing Event
    absent: dict[str, str] = {}  # metric → why it could not be computed
    reference_departure: Departure | None = None
    rtt_us: RoundTrip | None = None  # realtime runs
    model: ModelUsed | None = None  # the controller's model, where it was identified
    # Where the result came from.
    mcap: str | None = None  # the log
    warning: str | None = None  # the log was truncated: the metrics are those of what could be read
    problems: list[str] = []  # the log is damaged, one line per problem
    placement: dict[str, str] = {}  # service → agent, for placed runs
    rss_mb: dict[str, float] = {}  # peak resident memory of each service
    cpu: dict[str, CpuUse] = {}  # CPU time of each service (services of this machine)
    ticks_per_s: float | None = None  # the plant's pace between its first and last progress line (this machine)
    failed: dict[str, int | None] = {}  # services that did not exit 0 → their exit code
    failure: str | None = None  # what the failed services said
    signal: int | None = None  # the signal that stopped the run


ENCODER = msgspec.json.Encoder()


def to_json(result: RunResult) -> bytes:
    return ENCODER.encode(result)


def from_json(data: bytes | str) -> RunResult:
    """A result back from `ctm run --json`'s output; msgspec.ValidationError names a bad field."""
    return msgspec.json.decode(data, type=RunResult)


def as_dict(result: RunResult) -> dict[str, Any]:
    """Plain JSON-able values, for flattening into a campaign's rows."""
    return msgspec.to_builtins(result)


def schema() -> dict[str, Any]:
    """The JSON Schema of RunResult, self-contained (its parts under `$defs`)."""
    return msgspec.json.schema(RunResult)
