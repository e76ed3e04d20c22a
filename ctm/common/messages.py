"""The wire messages: small typed msgspec Structs, MessagePack on the wire, JSON in the logs.

On the wire each message is a MessagePack map from field name to value (msgspec's default, not
an array). An optional field (`State.dq`, `State.rtt_us`) is left out when it has no value, never
sent as nil. Arrays are flat lists of floats so that Foxglove can plot `q[0]`. Each type has one
encoder and one decoder, made once at import; `SCHEMA_HASH` fingerprints all of them so that two
services built from different message definitions notice it at the handshake instead of
mis-decoding.
"""

from __future__ import annotations

import copy
import hashlib
import json
from typing import Generic, Literal, TypeVar

import msgspec

# How the torque applied over the last tick came about (State.applied_as).
AppliedAs = Literal["command", "clamped", "held", "safe", "initial"]


class State(msgspec.Struct, frozen=True, kw_only=True, omit_defaults=True):
    """What the plant measures at tick `seq` (time `t` = seq·T), and what its gateway did.

    `q` are the joint positions; `dq` the velocities, only where the drive measures them. `safe`:
    the gateway holds the drive in its safe state (the controller should not integrate). `applied`
    is the torque the drive applied over the last tick [t − T, t) (empty where the drive cannot
    say, e.g. a brake), `applied_seq` the Torque it came from (−1: none), and `applied_as` how:
    the controller's torque as sent (`command`), clamped to the limits (`clamped`), an earlier
    torque held after a deadline miss (`held`), the safe state's (`safe`), or the hold before the
    first Torque took effect (`initial`). `rtt_us` is the round trip of the previous tick (State
    published → its Torque received; absent in lockstep or after a miss) and `misses` the deadline
    misses so far, so that timing goes into the log with the data."""

    seq: int
    t: float
    q: list[float]
    safe: bool
    applied: list[float]
    applied_seq: int
    applied_as: AppliedAs
    misses: int
    dq: list[float] | None = None
    rtt_us: float | None = None


class Torque(msgspec.Struct, frozen=True, kw_only=True):
    """The controller's answer to State `seq` (time `t`): joint torques in N·m."""

    seq: int
    t: float
    tau: list[float]


class Telemetry(msgspec.Struct, frozen=True, kw_only=True):
    """The controller's internals at tick `seq`, after using State `seq`: the reference (q_d, q̇_d),
    the estimates q̂_k and q̂̇_k corrected with q_k, the outer-loop input u (10), the robust signal
    u_ψ, and the torque it sent."""

    seq: int
    t: float
    q_d: list[float]
    dq_d: list[float]
    q_hat: list[float]
    dq_hat: list[float]
    u: list[float]
    u_psi: list[float]
    tau: list[float]


class Truth(msgspec.Struct, frozen=True, kw_only=True):
    """Ground truth of a simulator at tick `seq`, for evaluation only; controllers never read it.
    `tau_applied` is the torque the plant holds over [t, t + T) after the gateway's checks."""

    seq: int
    t: float
    q: list[float]
    dq: list[float]
    tau_d: list[float]
    tau_applied: list[float]


class Counts(msgspec.Struct, frozen=True, kw_only=True):
    """What a plant's gateway counted over a run."""

    missed: int = 0  # deadline misses: no valid Torque due by its tick
    max_consecutive_misses: int = 0  # the longest streak of them
    rejected: int = 0  # Torques refused: undecodable, wrong length, non-finite, wrong seq
    forged: int = 0  # Torques without the run's authenticator (common/auth.py), never applied
    replayed: int = 0  # Torques already received (their seal's counter not newer), dropped
    clamped: int = 0  # Torques applied within the torque or rate limits instead of as sent
    watchdog: int = 0  # times the watchdog put the drive in its safe state
    rearmed: int = 0  # times `ctm arm` took it out again
    late: int = 0  # Torques that arrived after their deadline (realtime)
    overrun: int = 0  # ticks the plant itself started more than half a period late (realtime)


class Event(msgspec.Struct, frozen=True, kw_only=True, omit_defaults=True):
    """Something that happened once: run start and end, watchdog trips, rejected messages.

    `seq` is the tick it happened at (−1: none). The plant's `start` Event gives in `wall_ns` the
    wall-clock time of tick 0 (ns since the epoch) and in `channels` the message kinds the run will
    have; its `end` and `aborted` Events carry the gateway's `counts`."""

    t: float
    source: str
    kind: str
    detail: str = ""
    seq: int = -1
    counts: Counts = Counts()
    wall_ns: int = 0
    channels: list[str] = []


MESSAGES: dict[str, type[msgspec.Struct]] = {
    "state": State,
    "torque": Torque,
    "telemetry": Telemetry,
    "truth": Truth,
    "event": Event,
}
TICK_KINDS = ("state", "torque", "telemetry", "truth")  # one message of each per tick
TickKind = Literal["state", "torque", "telemetry", "truth"]
BATCH = "batch"  # the kind (and key chunk) of a Batch


class Sealed(msgspec.Struct, frozen=True, kw_only=True):
    """One message as its sender would have put it on `ctm/<run>/<kind>`: the payload and its seal
    (common/auth.py: the attachment it would have carried, bound to that key expression and to the
    sender's counter on it; empty without a run key)."""

    kind: TickKind
    payload: bytes
    seal: bytes


class Batch(msgspec.Struct, frozen=True, kw_only=True):
    """Lockstep only: what one sender has for the recorder over several ticks, put at once on
    `ctm/<run>/batch` instead of one message a tick; each message keeps its own seal, checked (and
    its counter against replays) as if it had come on its own key (docs/distributed.md, Batches)."""

    messages: list[Sealed]

M = TypeVar("M", bound=msgspec.Struct)


class Codec(Generic[M]):
    """MessagePack encoder and typed decoder of one message type, made once."""

    def __init__(self, kind: type[M]) -> None:
        self.kind = kind
        self._encoder = msgspec.msgpack.Encoder()
        self._decoder = msgspec.msgpack.Decoder(kind)

    def encode(self, message: M) -> bytes:
        return self._encoder.encode(message)

    def decode(self, payload: bytes) -> M:
        """Raises msgspec.DecodeError (or ValidationError) naming what is wrong."""
        return self._decoder.decode(payload)


CODECS: dict[str, Codec] = {topic: Codec(kind) for topic, kind in MESSAGES.items()}
BATCH_CODEC: Codec[Batch] = Codec(Batch)


def _concrete(node: dict, components: dict) -> dict:
    """A schema node in the form the Foxglove family's parsers read: every property with a concrete
    `type`, no `$ref` (inlined), and an optional field as its value's type alone (it is left out
    when absent, never null)."""
    if "$ref" in node:
        node = copy.deepcopy(components[node["$ref"].rsplit("/", 1)[-1]])
    if "anyOf" in node:
        (node,) = [alternative for alternative in node["anyOf"] if alternative.get("type") != "null"]
    node = {key: value for key, value in node.items() if key != "default" or value is not None}
    if "enum" in node:
        node["type"] = "string"
    if "items" in node:
        node["items"] = _concrete(node["items"], components)
    if "properties" in node:
        node["properties"] = {name: _concrete(value, components) for name, value in node["properties"].items()}
    return node


def json_schema(kind: type[msgspec.Struct]) -> dict:
    """A self-contained JSON Schema with `"type": "object"` at the top, as Foxglove wants."""
    _, components = msgspec.json.schema_components([kind])
    return _concrete(components[kind.__name__], components)


def json_schema_bytes(kind: type[msgspec.Struct]) -> bytes:
    """`json_schema` as the bytes an MCAP or a Foxglove channel registers."""
    return json.dumps(json_schema(kind)).encode()


def all_schemas() -> dict[str, dict]:
    """Every wire message's schema: the logged ones and the Batch that carries some of them."""
    return {kind.__name__: json_schema(kind) for kind in (*MESSAGES.values(), Batch)}


SCHEMA_HASH = hashlib.sha256(json.dumps(all_schemas(), sort_keys=True).encode()).hexdigest()[:12]
