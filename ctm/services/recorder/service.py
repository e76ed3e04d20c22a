"""The recorder process: everything under `ctm/<run>/**` into one MCAP, through LogWriter.

It announces itself only once it sees the plant and the controller, that is once it has a link
to each (peers do not forward for each other), so the plant's tick 0 finds it subscribed to
both. It finalises the log when the plant's end (or abort) Event has come and every message of
the announced ticks is in, on every channel the plant's start Event announced (no Truth from a
drive without ground truth), or GRACE_S after that Event; on
SIGTERM or SIGINT too, once it has written what had already arrived. A message it cannot
decode, or one with a NaN that the JSON log cannot carry, goes into the log as an Event
instead: never a crash, never a log that cannot be read. Beside the run's messages it writes
the viewers' (ctm.runtime.views): the arm's frames and links for the 3D panel, the Events as log lines.

In lockstep, part of each tick comes in Batches (the plant's Truth, ctm's controller's Telemetry:
the node hands over their messages one by one), up to a Batch later than the tick's State; the
recorder holds each tick until all of it is in and writes it State first, ticks in order, so that
a chunk of the log still holds whole ticks. Realtime is written as it arrives.
"""

from __future__ import annotations

import heapq
import os
import time
from collections import Counter
from typing import Callable
from pathlib import Path

import msgspec
import zenoh

from ctm.common.keys import run_wildcard
from ctm.common.messages import BATCH, CODECS, TICK_KINDS, Event
from ctm.common.scenario import Scenario
from ctm.runtime.live import LiveView
from ctm.runtime.log import LogWriter
from ctm.runtime.views import Views
from ctm.runtime.transport import BATCH_TICKS, Node, PeerError, Received, Stopped, decode, non_finite_field, open_node

GRACE_S = 2.0
# In realtime the recorder is off the loop's path (its data may be dropped): on a small machine, let
# the plant and the controller have the CPU first, for fewer deadline misses.
NICENESS = 10
# How many ticks the recorder holds, waiting for the rest of the oldest: beyond that (a message that
# never came) it writes the oldest as it is.
HOLD_TICKS = 4 * BATCH_TICKS


def loggable(kind: str, payload: bytes) -> tuple[str, msgspec.Struct]:
    """What to log for one arrival: the message, or an Event that says why it cannot be logged."""
    unknown = "a Batch that cannot be decoded" if kind == BATCH else f"message on unknown key {kind}"
    message, why = decode(kind, payload) if kind in CODECS else (None, unknown)
    if message is not None and (field := non_finite_field(message)):
        why = f"{kind} with a non-finite {field}, which JSON cannot carry: not logged"
    return ("event", Event(t=0.0, source="recorder", kind="rejected", detail=why)) if why else (kind, message)


Write = Callable[[str, msgspec.Struct, int], None]  # (kind, message, arrival)


class TickOrder:
    """Holds the tick messages of each tick until every channel of it is in (or HOLD_TICKS later
    ticks are waiting), then writes the tick State first; ticks go out in order. A message of a tick
    already written, or a second one of a kind, is written as it comes."""

    def __init__(self, write: Write, channels: Callable[[], tuple[str, ...]]) -> None:
        self.write, self.channels = write, channels
        self.ticks: dict[int, dict[str, tuple[msgspec.Struct, int]]] = {}
        self.waiting: list[int] = []  # the held ticks' seqs, a heap
        self.written = -1  # the newest tick written

    def add(self, kind: str, message: msgspec.Struct, received: int) -> None:
        seq = message.seq
        tick = self.ticks.get(seq)
        if seq <= self.written or (tick is not None and kind in tick):
            self.write(kind, message, received)
            return
        if tick is None:
            tick = self.ticks[seq] = {}
            heapq.heappush(self.waiting, seq)
        tick[kind] = (message, received)
        complete = len(self.channels())
        while self.waiting and (len(self.ticks[self.waiting[0]]) >= complete or len(self.waiting) > HOLD_TICKS):
            self._write(heapq.heappop(self.waiting))

    def _write(self, seq: int) -> None:
        tick = self.ticks.pop(seq)
        for kind in TICK_KINDS:
            if kind in tick:
                self.write(kind, *tick[kind])
        self.written = max(self.written, seq)

    def flush(self) -> None:
        """Write every tick still held, in order."""
        while self.waiting:
            self._write(heapq.heappop(self.waiting))


class Recording:
    """Writes arrivals to the log (and the live view); knows when the run is over and complete.

    Log time is the run's own time: the wall-clock time of tick 0 (the plant's start Event) plus
    each message's `t`, so that every message of a tick shares one time and the viewer's timeline
    spans the run; publish time is when the message arrived (a Batch's messages: when it did). What
    arrives before the start Event waits for it. In lockstep the ticks pass through a TickOrder."""

    def __init__(self, writer: LogWriter, live: LiveView | None, lockstep: bool = False) -> None:
        self.writer, self.live = writer, live
        self.order = TickOrder(self._write, lambda: self.channels) if lockstep else None
        self.to_wall = time.time_ns() - time.perf_counter_ns()  # arrivals are stamped on the monotonic clock
        self.tick0: int | None = None  # wall-clock ns of tick 0, from the plant's start Event
        self.waiting: list[tuple[str, msgspec.Struct, int]] = []  # (kind, message, arrival) before it
        self.closing: Event | None = None  # the plant's end or aborted Event
        self.finish_by = float("inf")  # GRACE_S after it
        self.channels = TICK_KINDS  # what the plant's start Event announces (a drive without truth has none)
        self.forged: Counter[str] = Counter()

    def write(self, item: Received) -> None:
        kind, payload, received, authentic = item
        if not authentic:
            self._forged(kind, received)
            return
        kind, message = loggable(kind, payload)
        if kind == "event" and message.source == "plant":
            self._plant_event(message)
        if self.tick0 is None:
            self.waiting.append((kind, message, received))
            return
        self._log(kind, message, received)
        if self.waiting:
            for waiting in self.waiting:
                self._log(*waiting)
            self.waiting.clear()

    def _plant_event(self, event: Event) -> None:
        if event.kind == "start":
            self.tick0 = event.wall_ns or None
            self.channels = tuple(event.channels) or TICK_KINDS
        elif event.kind in ("end", "aborted"):
            self.closing, self.finish_by = event, time.monotonic() + GRACE_S

    def _forged(self, kind: str, received: int) -> None:
        """A message without the run's authenticator: not logged as the run's, counted, said once."""
        self.forged[kind] += 1
        if self.forged[kind] == 1:
            self.write_own(Event(t=0.0, source="recorder", kind="forged", detail=f"a message on {kind} without "
                                 "the run's authenticator: not logged (any more are counted)"), received)

    def write_own(self, event: Event, received: int | None = None) -> None:
        """An Event of the recorder's own, logged at its arrival (default: now)."""
        self._log("event", event, time.perf_counter_ns() if received is None else received)

    def _log(self, kind: str, message: msgspec.Struct, received: int) -> None:
        if self.order is not None and kind in TICK_KINDS:
            self.order.add(kind, message, received)
        else:
            self._write(kind, message, received)

    def _write(self, kind: str, message: msgspec.Struct, received: int) -> None:
        arrival = received + self.to_wall
        own = kind == "event" and message.source == "recorder"
        log_time = arrival if self.tick0 is None or own else self.tick0 + round(message.t * 1e9)
        written = self.writer.write(kind, message, log_time, arrival)
        if self.live is not None:
            for topic, data in written:
                self.live.log(topic, data, log_time)

    def close(self, replayed: str = "") -> None:
        """Log what still waits for a start Event that never came (at its arrival time), and the
        counts of forged messages and of the `replayed` ones the node dropped."""
        if self.order is not None:
            self.order.flush()  # on the run's time: before it is forgotten
        self.tick0 = None
        for waiting in self.waiting:
            self._write(*waiting)
        self.waiting.clear()
        if self.forged:
            counted = ", ".join(f"{n} {kind}" for kind, n in sorted(self.forged.items()))
            self.write_own(Event(t=0.0, source="recorder", kind="forged",
                                 detail=f"not logged, without the run's authenticator: {counted}"))
        if replayed:
            self.write_own(Event(t=0.0, source="recorder", kind="replayed",
                                 detail=f"not logged, already received (replays): {replayed}"))

    def time_left(self) -> float | None:
        """How long to wait for the next message: without a closing Event, as long as it takes."""
        return None if self.closing is None else max(0.0, self.finish_by - time.monotonic())

    def finished(self) -> bool:
        """Every tick the closing Event announced is in, or the grace time is over."""
        return self.closing is not None and (
            time.monotonic() >= self.finish_by
            or all(self.writer.counts[kind] >= self.closing.seq for kind in self.channels))


def record(node: Node, writer: LogWriter, live: LiveView | None = None) -> Event:
    """Write messages (and show them live) until the run is over and complete; returns the
    plant's closing Event. Stopped or left, it first writes what had already arrived."""
    recording = Recording(writer, live, lockstep=node.mode == "lockstep")
    try:
        while not recording.finished():
            item = node.next(recording.time_left())
            if item is None:
                continue
            recording.write(item)
            if recording.closing is not None:
                node.required = frozenset()  # the plant may leave now
    except (Stopped, PeerError) as err:  # a signal, or the plant gone: what had arrived is still the run's
        for item in node.received():
            recording.write(item)
        if recording.closing is None:  # say in the log why it ends here
            why = str(err) or "stopped by a signal"
            recording.write_own(Event(t=0.0, source="recorder", kind="aborted", detail=why))
        raise
    finally:
        recording.close(node.replay_tally())
    return recording.closing


def subscribe(node: Node, peer_timeout: float) -> None:
    """Subscribe to everything of the run, and return once the plant and the controller are proven.
    In lockstep key by key, and not to the State or the Torque the plant or the controller says it
    sends in its Batches (asked once both are proven, before this recorder announces itself, so
    before tick 0): nothing then crosses to the recorder a tick. A plant or controller that does
    not batch them (one of your own) is heard as ever."""
    lockstep = node.mode == "lockstep"
    for key_expr in [node.keys[kind] for kind in ("event", "telemetry", "truth", BATCH)] if lockstep else [
            run_wildcard(node.run)]:
        node.subscribe(key_expr)
    node.wait_for(("plant", "controller"), peer_timeout)
    for kind, sender in (("state", "plant"), ("torque", "controller")) if lockstep else ():
        if kind not in node.batched_by(sender):
            node.subscribe(node.keys[kind])


def main(scenario: Scenario, config: zenoh.Config, run: str, out: Path, key: bytes, peer_timeout: float = 10.0,
         live_port: int | None = None) -> None:
    """Record one run into `out` (an .mcap path); with `live_port`, serve it to Foxglove as it goes."""
    live = None
    try:
        with open_node("recorder", run, scenario.clock.mode, config, key, scenario) as node:
            if scenario.clock.mode == "realtime":  # in lockstep it paces the loop (its links block when it lags): no nice
                # This thread and those it starts from now on; not Zenoh's runtime, started with the
                # session: niced with the rest, on two saturated cores it starved past its links'
                # 1 s lease, and the recorder "lost every Zenoh link" mid-run.
                os.nice(NICENESS)
            if live_port is not None:
                live = LiveView(live_port)
            subscribe(node, peer_timeout)
            node.required = frozenset({"plant"})
            writer = LogWriter(out, scenario, run, views=Views(scenario))
            try:
                node.announce()
                closing = record(node, writer, live)
            finally:
                writer.close()
    finally:
        if live is not None:
            live.close()
    if closing.kind == "aborted":
        raise PeerError(f"the plant aborted run {run}: {closing.detail} (log finalised: {out})")
