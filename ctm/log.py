"""One MCAP per run: JSON messages with JSON Schemas (so Foxglove plots `q[0]`), the scenario and
software versions as metadata, and at the end the count of messages received per channel.

The writer ends a chunk every `flush_every` messages, so a recorder that is killed loses at most
that many; the reader then falls back to streaming up to the last complete chunk and says how far
it got.
"""

from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass, field
from pathlib import Path
from struct import error as StructError
from typing import BinaryIO

import msgspec
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from common.messages import MESSAGES, SCHEMA_HASH, json_schema_bytes
from common.scenario import Scenario, from_json, to_json
from common.trace import Trace, TraceBuilder

RUN_METADATA = "ctm.run"
COUNTS_METADATA = "ctm.counts"
PACKAGES = ("ctm", "eclipse-zenoh", "pin", "numpy", "msgspec", "mcap", "mujoco")
# What the mcap readers raise on a cut-off file: a short read surfaces as struct.error, a footer
# offset past the end as OSError, a garbled length as McapError.
READ_ERRORS = (McapError, EOFError, ValueError, StructError, OSError)


class LogError(ValueError):
    """A file that is not a readable ctm log, with the reason."""


def versions() -> dict[str, str]:
    found = {}
    for name in PACKAGES:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = "absent"
    return found


def topic(kind: str) -> str:
    return f"/{kind}"


class LogWriter:
    def __init__(self, path: Path, scenario: Scenario, run_id: str, *, flush_every: int = 1000) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"ctm {versions()['ctm']}")
        self._encoder = msgspec.json.Encoder()
        self._channels = {}
        for kind, struct in MESSAGES.items():
            schema = self._writer.register_schema(struct.__name__, "jsonschema", json_schema_bytes(struct))
            self._channels[kind] = self._writer.register_channel(topic(kind), "json", schema)
        self._writer.add_metadata(RUN_METADATA, {
            "run_id": run_id,
            "scenario": to_json(scenario).decode(),
            "schema_hash": SCHEMA_HASH,
            **{f"version.{k}": v for k, v in versions().items()},
        })
        self.counts = {kind: 0 for kind in MESSAGES}
        self.flush_every = flush_every
        self._since_flush = 0

    def write(self, kind: str, message: msgspec.Struct, log_time_ns: int, publish_time_ns: int | None = None) -> bytes:
        """Append one message (publish time: when it arrived; by default its log time); returns its
        JSON, for whoever else wants to show it (a live view)."""
        data = self._encoder.encode(message)
        self._writer.add_message(self._channels[kind], log_time=log_time_ns, data=data,
                                 publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
                                 sequence=self.counts[kind])
        self.counts[kind] += 1
        self._since_flush += 1
        if self._since_flush >= self.flush_every:
            self.flush()
        return data

    def flush(self) -> None:
        """End the open chunk and push it to the disk."""
        self._writer.flush()
        self._since_flush = 0

    def close(self) -> None:
        self._writer.add_metadata(COUNTS_METADATA, {k: str(v) for k, v in self.counts.items()})
        self._writer.finish()
        self._file.close()


@dataclass
class Log:
    trace: Trace
    run_id: str
    metadata: dict[str, str]
    counts: dict[str, int]  # messages per channel, as read
    complete: bool  # False: truncated, read up to the last complete chunk
    warning: str = ""
    events: list[dict] = field(default_factory=list)


def read_log(path: Path) -> Log:
    """The run in an MCAP written by the recorder, or a LogError naming what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such file")
    with open(path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise LogError(f"{path}: not an MCAP file")
    try:
        return _read(path, seeking=True)
    except LogError:
        raise
    except READ_ERRORS:
        return _read(path, seeking=False)


def _read(path: Path, *, seeking: bool) -> Log:
    decoders = {topic(kind): (kind, msgspec.json.Decoder(struct)) for kind, struct in MESSAGES.items()}
    metadata: dict[str, str] = {}
    recorded_counts: dict[str, str] = {}
    builder: TraceBuilder | None = None
    counts = {kind: 0 for kind in MESSAGES}
    pending: list[tuple[str, msgspec.Struct]] = []
    truncated = False
    with open(path, "rb") as f:
        reader = make_reader(f) if seeking else NonSeekingReader(f)
        if seeking:
            for record in reader.iter_metadata():
                if record.name == RUN_METADATA:
                    metadata = dict(record.metadata)
                elif record.name == COUNTS_METADATA:
                    recorded_counts = dict(record.metadata)
        try:
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                if channel.topic not in decoders:
                    continue
                kind, decoder = decoders[channel.topic]
                pending.append((kind, decoder.decode(message.data)))
                counts[kind] += 1
        except READ_ERRORS:
            if seeking:
                raise
            truncated = True
        if not seeking and not metadata:
            f.seek(0)
            metadata = _stream_metadata(f)
    if "scenario" not in metadata:
        if truncated:
            raise LogError(f"{path}: MCAP truncated before its {RUN_METADATA} metadata: nothing to evaluate")
        raise LogError(f"{path}: an MCAP, but not a ctm run log (no {RUN_METADATA} metadata)")
    try:
        scenario = from_json(metadata["scenario"])
    except msgspec.DecodeError as err:
        raise LogError(f"{path}: the scenario in its {RUN_METADATA} metadata does not decode: {err}") from None
    builder = TraceBuilder(scenario)
    for kind, message in pending:
        if kind == "event":
            builder.add_event(message)
        else:
            builder.add(**{kind: message})
    try:
        trace = builder.build()
    except ValueError as err:
        raise LogError(f"{path}: {err}") from None
    complete = seeking and bool(recorded_counts)
    warning = ""
    if not complete:
        warning = (f"{path}: log is truncated (the recorder did not finish it); read {trace.ticks} ticks "
                   f"up to t = {trace.t[-1]:.3f} s of {scenario.duration:g} s")
    return Log(trace, metadata.get("run_id", ""), metadata, counts, complete, warning, builder.events)


def _stream_metadata(f: BinaryIO) -> dict[str, str]:
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    try:
        for record in StreamReader(f, skip_magic=False).records:
            if isinstance(record, Metadata) and record.name == RUN_METADATA:
                return dict(record.metadata)
    except READ_ERRORS:
        pass
    return {}
