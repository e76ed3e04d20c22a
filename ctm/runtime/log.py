"""One MCAP per run: JSON messages with JSON Schemas (so Foxglove plots `q[0]`), the scenario and
software versions as metadata, and at the end the count of messages received per channel.

The writer ends a chunk once it holds `flush_every` messages, at the next State (ticks arrive
State first, so a chunk holds whole ticks and a lost one loses whole ticks): a recorder that is
killed loses about that many; the reader then falls back to streaming up to the last complete chunk and says how far
it got (truncated, a warning). Damage is a problem line each, and the rest is still read: a chunk
that does not decompress or fails its CRC is skipped (the others are found through the summary's
chunk index, or one after the other in a truncated file) with the ticks it took; a message that
does not decode is skipped, named by its channel and tick.
"""

from __future__ import annotations

import importlib.metadata
import io
from dataclasses import dataclass, field
from pathlib import Path
from struct import error as StructError
from typing import TYPE_CHECKING, BinaryIO, Callable, Collection, Sequence, TypeVar

import msgspec
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, DataEnd, McapRecord, Message, Metadata
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer
from zstandard import ZstdError

from ctm.common.messages import MESSAGES, SCHEMA_HASH, TICK_KINDS, State, json_schema_bytes
from ctm.common.outcome import closing_event
from ctm.common.scenario import Scenario, from_json, to_json
from ctm.common.trace import Trace, TraceBuilder
from ctm.runtime.views import VIEW_TOPICS, view_schema

if TYPE_CHECKING:
    from ctm.runtime.views import Views

RUN_METADATA = "ctm.run"
COUNTS_METADATA = "ctm.counts"
PACKAGES = ("ctm", "eclipse-zenoh", "pin", "numpy", "msgspec", "mcap", "mujoco")
# What the mcap readers raise on a cut-off or damaged file: a short read surfaces as struct.error, a
# footer offset past the end as OSError, a garbled length as McapError, garbled text as a ValueError.
READ_ERRORS = (McapError, EOFError, ValueError, StructError, OSError)
# A chunk's data can also fail to decompress; a CRC that does not match is a ValueError.
CHUNK_ERRORS = (*READ_ERRORS, ZstdError)
MAGIC = b"\x89MCAP0\r\n"
RECORD_PREFIX = 1 + 8  # a record's opcode and length


class LogError(ValueError):
    """A file that is not a readable ctm log: the reason, after the damage (one line each) that led to it."""

    def __init__(self, reason: str, damage: Sequence[str] = ()) -> None:
        self.damage = list(damage)
        self.lines = [*self.damage, reason]
        super().__init__("\n".join(self.lines))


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


def channel_schemas() -> dict[str, tuple[str, bytes]]:
    """Every channel of a log (and of the live view): topic → (schema name, JSON Schema bytes).
    ctm's own messages, then the viewers' (ctm.runtime.views), which ctm's reader leaves alone."""
    own = {topic(kind): (struct.__name__, json_schema_bytes(struct)) for kind, struct in MESSAGES.items()}
    return own | {view: view_schema(view) for view in VIEW_TOPICS}


class LogWriter:
    """With `views`, every message also writes the view messages it makes (ctm.runtime.views)."""

    def __init__(self, path: Path, scenario: Scenario, run_id: str, *, flush_every: int = 1000,
                 views: Views | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"ctm {versions()['ctm']}")
        self._encoder = msgspec.json.Encoder()
        self._channels = {}
        for name, (schema_name, schema_data) in channel_schemas().items():
            schema = self._writer.register_schema(schema_name, "jsonschema", schema_data)
            self._channels[name] = self._writer.register_channel(name, "json", schema)
        self.views = views
        self._writer.add_metadata(RUN_METADATA, {
            "run_id": run_id,
            "scenario": to_json(scenario).decode(),
            "schema_hash": SCHEMA_HASH,
            **{f"version.{k}": v for k, v in versions().items()},
        })
        self.counts = {kind: 0 for kind in MESSAGES}
        self._sequence = dict.fromkeys(VIEW_TOPICS, 0)
        self.flush_every = flush_every
        self._since_flush = 0

    def write(self, kind: str, message: msgspec.Struct, log_time_ns: int,
              publish_time_ns: int | None = None) -> list[tuple[str, bytes]]:
        """Append one message (publish time: when it arrived; by default its log time) and its views,
        all at its log time; returns each topic and JSON written, for whoever else shows them (a live view)."""
        publish_time_ns = log_time_ns if publish_time_ns is None else publish_time_ns
        if kind == "state" and self._since_flush >= self.flush_every:  # a chunk ends between two ticks
            self.flush()
        written = [(topic(kind), self._add(topic(kind), message, log_time_ns, publish_time_ns, self.counts[kind]))]
        self.counts[kind] += 1
        for view, content in [] if self.views is None else self.views.of(kind, message, log_time_ns):
            written.append((view, self._add(view, content, log_time_ns, publish_time_ns, self._sequence[view])))
            self._sequence[view] += 1
        return written

    def _add(self, name: str, message: object, log_time_ns: int, publish_time_ns: int, sequence: int) -> bytes:
        data = self._encoder.encode(message)
        self._writer.add_message(self._channels[name], log_time=log_time_ns, data=data,
                                 publish_time=publish_time_ns, sequence=sequence)
        self._since_flush += 1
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
    problems: list[str] = field(default_factory=list)  # damage, one line each: what could not be read
    states: list[State] = field(default_factory=list)  # the trace's ticks' States, as recorded


def read_log(path: Path) -> Log:
    """The run in an MCAP written by the recorder, or a LogError naming what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such file")
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise LogError(f"{path}: not an MCAP file")
        reading = _Reading(path, finished=_finished(f))
        reading.read(f)
    return reading.log()


def _finished(f: BinaryIO) -> bool:
    """Whether the writer finished the file: only `Writer.finish` ends it with the magic again."""
    f.seek(0, io.SEEK_END)
    if f.tell() < 2 * len(MAGIC):
        return False
    f.seek(-len(MAGIC), io.SEEK_END)
    return f.read(len(MAGIC)) == MAGIC


def _index(f: BinaryIO) -> Summary | None:
    """A finished file's summary, found through its footer; None if it indexes no chunk."""
    f.seek(0)
    summary = SeekingReader(f).get_summary()
    return summary if summary is not None and summary.chunk_indexes else None


Indexed = TypeVar("Indexed", Chunk, Metadata)


def _record_at(f: BinaryIO, offset: int, length: int, kind: type[Indexed]) -> Indexed:
    """The record an index points to, read as the mcap SeekingReader reads a chunk (past its opcode and
    length), but from the bytes the index gives it: a garbled length inside cannot run past them."""
    f.seek(offset + RECORD_PREFIX)
    return kind.read(ReadDataStream(io.BytesIO(f.read(length - RECORD_PREFIX))))


class _Tick(msgspec.Struct):
    """The field that names a message's tick, for a message that does not decode whole."""

    seq: int


TICK = msgspec.json.Decoder(_Tick)


@dataclass
class _Chunk:
    """One chunk of the data section: the ticks of its messages, or what made it unreadable."""

    what: str = ""  # the problem, up to the ticks it lost; "" for a chunk that was read
    first: int | None = None  # the lowest and highest tick (seq) it holds
    last: int | None = None

    def saw(self, seq: int) -> None:
        self.first = seq if self.first is None else min(self.first, seq)
        self.last = seq if self.last is None else max(self.last, seq)


class _Reading:
    """A log's records gathered chunk by chunk, with what could not be read.

    The mcap readers' `iter_messages` ends at the first chunk that fails, so the chunks are read one
    by one (`breakup_chunk`, the readers' own, with their CRCs checked): a damaged chunk is skipped
    and the ones after it are still read."""

    def __init__(self, path: Path, finished: bool) -> None:
        self.path = path
        self.finished = finished
        self.decoders = {topic(kind): (kind, msgspec.json.Decoder(struct)) for kind, struct in MESSAGES.items()}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.pending: list[tuple[str, msgspec.Struct]] = []
        self.counts = {kind: 0 for kind in MESSAGES}
        self.chunks: list[_Chunk] = []
        self.problems: list[str] = []  # damage outside the chunks' contents

    def read(self, f: BinaryIO) -> None:
        """Through the summary's indexes when the file has them, else record after record from the start."""
        summary = None
        if self.finished:
            try:
                summary = _index(f)
            except READ_ERRORS as err:
                self.problems.append(f"{self.path}: its summary is unreadable ({_one_line(err)}), "
                                     "so it was read from the start")
        if summary:
            self.indexed(f, summary)
        else:
            self.streamed(f)

    def indexed(self, f: BinaryIO, summary: Summary) -> None:
        """Every metadata record and chunk through the summary's indexes: each is found wherever the
        one before it ended."""
        self.channels.update(summary.channels)
        for meta in summary.metadata_indexes:
            try:
                self.record(_record_at(f, meta.offset, meta.length, Metadata))
            except READ_ERRORS as err:
                self.problems.append(f"{self.path}: its {meta.name} metadata is unreadable ({_one_line(err)})")
        for index in sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset):
            self.chunk(lambda: _record_at(f, index.chunk_start_offset, index.chunk_length, Chunk))

    def streamed(self, f: BinaryIO) -> None:
        """Record after record from the start: all there is without a summary (a truncated file)."""
        f.seek(0, io.SEEK_END)
        size = f.tell()  # no record is longer than the file: a garbled length fails, not allocates
        f.seek(0)
        try:
            for record in StreamReader(f, emit_chunks=True, record_size_limit=size).records:
                if isinstance(record, DataEnd):
                    return  # the summary follows: nothing in it that the data section did not have
                if isinstance(record, Chunk):
                    self.chunk(lambda: record)
                else:
                    self.record(record)
        except READ_ERRORS as err:
            if self.finished:  # not cut off (a truncated file says so itself), so damaged
                where = f"after chunk {len(self.chunks)}" if self.chunks else "from its start"
                self.chunks.append(_Chunk(f"its data section is unreadable {where} ({_one_line(err)})"))

    def chunk(self, read: Callable[[], Chunk]) -> None:
        """The records of the chunk that `read` gives, its CRC checked; or why there are none."""
        number = len(self.chunks) + 1
        try:
            records = breakup_chunk(read(), validate_crc=True)
        except CHUNK_ERRORS as err:
            self.chunks.append(_Chunk(f"chunk {number} {_chunk_damage(err)}"))
            return
        self.chunks.append(_Chunk())
        for record in records:
            self.record(record, self.chunks[-1])

    def record(self, record: McapRecord, chunk: _Chunk | None = None) -> None:
        if isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Message):
            self.message(record, chunk)

    def message(self, message: Message, chunk: _Chunk | None) -> None:
        channel = self.channels.get(message.channel_id)
        if channel is None or channel.topic not in self.decoders:
            return  # another program's channel, or one whose Channel record was in a lost chunk
        kind, decoder = self.decoders[channel.topic]
        try:
            decoded = decoder.decode(message.data)
        except msgspec.DecodeError as err:  # one bad message, not the end of the log
            self.problems.append(f"{self.path}: {channel.topic} message {_named(message)} does not decode "
                                 f"({_one_line(err)}); skipped")
            return
        self.pending.append((kind, decoded))
        self.counts[kind] += 1
        if chunk is not None and kind in TICK_KINDS:
            chunk.saw(decoded.seq)

    def damage(self, kept: Collection[int] = (), steps: int | None = None) -> list[str]:
        """One line per problem; a lost chunk's names the ticks it took, once the run's are known."""
        lost = [f"{self.path}: {c.what}" + ("" if steps is None else f": {_lost_ticks(self.chunks, i, kept, steps)}")
                for i, c in enumerate(self.chunks) if c.what]
        return self.problems + lost

    def log(self) -> Log:
        run = self.metadata.get(RUN_METADATA, {})
        if "scenario" not in run:
            if not self.finished:
                raise LogError(f"{self.path}: MCAP truncated before its {RUN_METADATA} metadata: nothing to evaluate",
                               self.damage())
            raise LogError(f"{self.path}: an MCAP, but not a ctm run log (no {RUN_METADATA} metadata)", self.damage())
        try:
            scenario = from_json(run["scenario"])
        except msgspec.DecodeError as err:
            raise LogError(f"{self.path}: the scenario in its {RUN_METADATA} metadata does not decode: {err}",
                           self.damage()) from None
        builder = TraceBuilder(scenario)
        for kind, message in self.pending:
            if kind == "event":
                builder.add_event(message)
            else:
                builder.add(**{kind: message})
        try:
            # A run the plant closed before any tick had its Telemetry is evaluated still: its outcome says why.
            trace = builder.build(allow_empty=closing_event(builder.events) is not None)
        except ValueError as err:
            raise LogError(f"{self.path}: {err}", self.damage(steps=scenario.steps)) from None
        warning = ""
        if not self.finished:
            upto = f" up to t = {trace.t[-1]:.3f} s" if trace.ticks else ""
            warning = (f"{self.path}: log is truncated (the recorder did not finish it); read {trace.ticks} ticks"
                       f"{upto} of {scenario.duration:g} s")
        return Log(trace, run.get("run_id", ""), run, self.counts, self.finished, warning, builder.events,
                   self.damage(set(trace.seq.tolist()), scenario.steps), [builder.states[s] for s in trace.seq.tolist()])


def _chunk_damage(err: Exception) -> str:
    if isinstance(err, CRCValidationError):
        return f"fails its CRC check (stored {err.expected:#010x}, computed {err.actual:#010x})"
    if isinstance(err, ZstdError):
        return f"does not decompress ({_one_line(err)})"
    return f"is corrupt ({_one_line(err)})"


def _named(message: Message) -> str:
    """A message by its tick, when its bytes still say it; else by its index on its channel and log time."""
    try:
        return f"of tick {TICK.decode(message.data).seq}"
    except msgspec.DecodeError:
        return f"at index {message.sequence} (log time {message.log_time} ns)"


def _lost_ticks(chunks: list[_Chunk], i: int, kept: Collection[int], steps: int) -> str:
    """The ticks missing from the trace between the chunks read before chunk `i` and those read after it.

    Messages are written as they arrive, so a chunk holds the ticks between its neighbours', and the
    ticks at either edge it shares with them."""
    before = max((c.last for c in chunks[:i] if c.last is not None), default=0)
    after = min((c.first for c in chunks[i + 1:] if c.first is not None), default=None)
    missing = [s for s in range(before, steps if after is None else after + 1) if s not in kept]
    if not missing:
        return "no tick lost"
    if after is None:
        return f"ticks from {missing[0]} on lost"
    return _spans(missing) + " lost"


def _spans(ticks: list[int]) -> str:
    """Sorted ticks as runs: "tick 7", "ticks 250 to 499", "ticks 3 to 5, 9"."""
    runs: list[list[int]] = []
    for tick in ticks:
        if runs and tick == runs[-1][-1] + 1:
            runs[-1][-1] = tick
        else:
            runs.append([tick, tick])
    text = ", ".join(str(a) if a == b else f"{a} to {b}" for a, b in runs)
    return ("tick " if len(ticks) == 1 else "ticks ") + text


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__
