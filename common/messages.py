"""The wire messages: small typed msgspec Structs, MessagePack on the wire, JSON in the logs.

Arrays are flat lists of floats so that Foxglove can plot `q[0]`. Each type has one encoder and
one decoder, made once at import; `SCHEMA_HASH` fingerprints all of them so that two services
built from different message definitions notice it at the handshake instead of mis-decoding.
"""

from __future__ import annotations

import hashlib
import json
from typing import Generic, TypeVar

import msgspec


class State(msgspec.Struct, frozen=True):
    """What the plant measures at tick `seq` (time `t` = seq·T): joint positions, and velocities
    only where a tachometer exists. `rtt_us` is the round trip of the previous tick (State
    published → its Torque received; None in lockstep or when it missed) and `misses` the
    deadline misses so far, so that timing goes into the log with the data."""

    seq: int
    t: float
    q: list[float]
    dq: list[float] | None = None
    rtt_us: float | None = None
    misses: int = 0


class Torque(msgspec.Struct, frozen=True):
    """The controller's answer to State `seq`: joint torques in N·m."""

    seq: int
    tau: list[float]


class Telemetry(msgspec.Struct, frozen=True):
    """The controller's internals at tick `seq`, for the log: reference, estimates, loop signals."""

    seq: int
    t: float
    q_d: list[float]
    dq_d: list[float]
    q_hat: list[float]
    dq_hat: list[float]
    u: list[float]
    u_psi: list[float]
    tau: list[float]


class Truth(msgspec.Struct, frozen=True):
    """Ground truth of a simulator at tick `seq`, for evaluation only; controllers never read it.
    `tau_applied` is the torque the plant holds over [t, t + T) after the gateway's checks."""

    seq: int
    t: float
    q: list[float]
    dq: list[float]
    tau_d: list[float]
    tau_applied: list[float]


class Event(msgspec.Struct, frozen=True):
    """Something that happened once: run start and end, watchdog trips, rejected messages."""

    t: float
    source: str
    kind: str
    detail: str = ""
    seq: int = -1
    counts: dict[str, int] = {}


MESSAGES: dict[str, type[msgspec.Struct]] = {
    "state": State,
    "torque": Torque,
    "telemetry": Telemetry,
    "truth": Truth,
    "event": Event,
}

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


def json_schema(kind: type[msgspec.Struct]) -> dict:
    """A self-contained JSON Schema with `"type": "object"` at the top, as Foxglove wants."""
    (component,), components = msgspec.json.schema_components([kind])
    return components[kind.__name__]


def json_schema_bytes(kind: type[msgspec.Struct]) -> bytes:
    """`json_schema` as the bytes an MCAP or a Foxglove channel registers."""
    return json.dumps(json_schema(kind)).encode()


def all_schemas() -> dict[str, dict]:
    return {kind.__name__: json_schema(kind) for kind in MESSAGES.values()}


SCHEMA_HASH = hashlib.sha256(json.dumps(all_schemas(), sort_keys=True).encode()).hexdigest()[:12]
