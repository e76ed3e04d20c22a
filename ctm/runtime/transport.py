"""Zenoh for every ctm service: the one place that builds configs, and the service's node.

Config: a JSON5 file (`--config`, else the file named by `ZENOH_CONFIG`) or the embedded default,
with `--connect` / `--listen` endpoints laid over it. The embedded default is a peer on loopback
with multicast scouting off and an OS-chosen listening port, so a local run needs no router and
two runs on one machine never fight over a port: the launcher gives the plant a free port to
listen on, the others connect to it, and gossip through the plant completes the mesh (in peer
mode a peer does not forward for others, so every pair needs its own link).

Node: a service's session. Zenoh callbacks only push `(kind, payload, receive time, authentic)`
into one queue; the service's own loop takes them out and does every put, so no Zenoh call ever
runs inside a callback. With the run's key (common/auth.py) every message the node publishes
carries its authenticator as the Zenoh attachment, and every message it receives is marked
authentic or not. Liveliness tokens of the run's services arrive in the same queue and keep
`peers` up to date; a peer with another schema hash, a required peer that goes away, or SIGTERM
ends the service's loop with an exception that carries the message to print.
"""

from __future__ import annotations

import gc
import json
import math
import os
import queue
import sys
import threading
import time
from collections import deque
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, Mapping, Sequence

import msgspec
import zenoh

from ctm.common.auth import authentic, tag
from ctm.common.keys import data_keys, parse_token, scenario_key, token_key, tokens_of_run
from ctm.common.messages import CODECS, SCHEMA_HASH, Event
from ctm.common.scenario import Scenario, ScenarioMismatch, differences, from_json, scenario_hash, to_json
from ctm.runtime.signals import on_stop_signals

EMBEDDED: dict = {
    "mode": "peer",
    "scouting": {"multicast": {"enabled": False}},  # gossip stays on: it completes the mesh
    "transport": {"link": {"tx": {
        "lease": 1000,  # a hung peer's token goes within about a second
        # Express messages are a batch each; two per queue (the default) overflow whenever the
        # sending thread is descheduled for a millisecond, and realtime then drops. 16 batches
        # ride out a 16 ms stall; only a link that stays congested drops.
        "queue": {"size": {"real_time": 16, "data": 16}},
    }}},
    "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
    "connect": {
        "endpoints": [],
        # Services start together and the plant listens only after its imports: retry soon.
        "retry": {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 1.5},
    },
}
ALIVE = "alive"  # inbox tag of a liveliness change, beside the message kinds
QUERY = "query"  # inbox tag of a query to one of the node's queryables: (QUERY, query, its key expression)
POLL_S = 0.2  # how often a blocked loop looks at the stop flag
SCENARIO_TIMEOUT_S = 5.0  # how long to wait for a peer to say which scenario it runs
MISMATCH_LINGER_S = 2.0  # how long a service that refused a peer's scenario still answers what its own is
LINK_SETTLE_S = 0.05  # how long a node that saw a peer go looks whether its links went too


# Zenoh's runtime, for a lockstep service: all its pools (accept, rx, tx, net) handed over to one
# thread. A lockstep service handles a few small messages a tick, one after the other, so more
# threads only add wake-ups between them: measured, ~15 % less CPU per tick over the three services
# (the README's Speed). Realtime keeps Zenoh's default pools.
LOCKSTEP_RUNTIME = ("(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), rx: (handover: app), "
                    "net: (handover: app))")


def size_runtime(mode: str, env: dict[str, str] | os._Environ = os.environ) -> None:
    """Size Zenoh's runtime for `mode`, before this process opens its first session (Zenoh reads
    ZENOH_RUNTIME then); one that the environment gives already is kept."""
    if mode == "lockstep":
        env.setdefault("ZENOH_RUNTIME", LOCKSTEP_RUNTIME)


class PeerError(RuntimeError):
    """The service cannot go on: a peer is missing, incompatible or gone. The text says which."""


class Stopped(Exception):
    """SIGTERM or SIGINT arrived; the service winds down cleanly."""


def zenoh_config(connect: Sequence[str] = (), listen: Sequence[str] = (), file: Path | None = None,
                 env: Mapping[str, str] = os.environ) -> zenoh.Config:
    # Zenoh's low-latency transport (no priority queues or batching) was tried for lockstep: +50 %
    # bare round trips, but with it a third of local runs' peers never found each other.
    source = file or env.get("ZENOH_CONFIG")
    config = zenoh.Config.from_file(str(source)) if source else zenoh.Config.from_json5(json.dumps(EMBEDDED))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return config


def publisher_options(kind: str, mode: str) -> dict:
    """Lockstep blocks rather than drops: the loop waits anyway, and the log must lose nothing.
    Realtime never lets a congested link stall the loop: data is dropped at a full queue (the
    log's counts then say what was lost), the loop's own messages go first and unbatched. Events
    are rare and say what happened, so they block in both modes."""
    if kind == "event" or mode == "lockstep":
        return {"congestion_control": zenoh.CongestionControl.BLOCK}
    if kind in ("state", "torque"):
        return {"congestion_control": zenoh.CongestionControl.DROP, "priority": zenoh.Priority.REAL_TIME,
                "express": True}
    return {"congestion_control": zenoh.CongestionControl.DROP}


Received = tuple[str, bytes, int, bool]  # (message kind, payload, perf_counter_ns at receipt, authentic)


class Signed:
    """A publisher whose every payload carries its authenticator (none without a key)."""

    def __init__(self, publisher: zenoh.Publisher, key: bytes | None) -> None:
        self.publisher, self.key = publisher, key

    def put(self, payload: bytes) -> None:
        self.publisher.put(payload, attachment=None if self.key is None else tag(self.key, payload))


class Node:
    """One service of one run on its Zenoh session (see the module's docstring)."""

    def __init__(self, session: zenoh.Session, service: str, run: str, mode: str, key: bytes | None,
                 scenario: Scenario | None) -> None:
        self.session = session
        self.key = key  # None: nothing signed, everything taken as authentic (tests, tools)
        self.scenario = scenario  # None: a tool that is not part of the run's experiment
        self.service = service
        self.run = run
        self.mode = mode
        self.keys = data_keys(run)
        self._kind_of = {key: kind for kind, key in self.keys.items()}
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.peers: set[str] = set()
        self.routed = False  # the run's services reach this one through a router
        self.required: frozenset[str] = frozenset()
        self.stopping = False
        self._held: deque[Received] = deque()
        self._handlers: dict[str, Callable[[zenoh.Query], None]] = {}
        self._answering: list[threading.Thread] = []
        self._declared = [session.liveliness().declare_subscriber(tokens_of_run(run), self._on_token, history=True)]
        self._events = self.publisher("event")
        if scenario is not None:
            self._serve_constant(scenario_key(run, service), to_json(scenario))

    # Callbacks: no Zenoh calls here, only the queue.
    def _on_sample(self, sample: zenoh.Sample) -> None:
        received = time.perf_counter_ns()
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        attachment = None if sample.attachment is None else sample.attachment.to_bytes()
        ok = self.key is None or authentic(self.key, payload, attachment)
        self.inbox.put((self._kind_of.get(key, key), payload, received, ok))

    def _on_token(self, sample: zenoh.Sample) -> None:
        self.inbox.put((ALIVE, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def subscribe(self, key_expr: str) -> None:
        """Deliver the messages under `key_expr` to the inbox, tagged with their kind (or key)."""
        self._declared.append(self.session.declare_subscriber(key_expr, self._on_sample))

    def answer(self, key_expr: str, handler: Callable[[zenoh.Query], None]) -> None:
        """Answer the queries on `key_expr` with `handler`, called from the service's own loop (the
        callback only queues the query) whenever it waits for a message, at the start too."""
        self._handlers[key_expr] = handler
        self._declared.append(self.session.declare_queryable(
            key_expr, lambda query: self.inbox.put((QUERY, query, key_expr))))

    def _serve_constant(self, key_expr: str, payload: bytes) -> None:
        """Answer every query on `key_expr` with `payload`, from a thread of its own: two services
        that ask each other at once (each from its loop) must not wait for each other's loop."""
        queryable = self.session.declare_queryable(key_expr)
        self._declared.append(queryable)

        def answer() -> None:
            for query in queryable:  # ends when the queryable goes with the session
                with query:
                    query.reply(query.key_expr, payload)

        thread = threading.Thread(target=answer, daemon=True, name=f"answers {key_expr}")
        thread.start()
        self._answering.append(thread)

    def join_answering(self, timeout: float = 2.0) -> None:
        """Wait for the answering threads, once the session is closed: one still leaving Zenoh's
        recv while the interpreter finalises is killed inside Rust, which aborts the process."""
        for thread in self._answering:
            thread.join(timeout)

    def publisher(self, kind: str) -> Signed:
        return Signed(self.session.declare_publisher(self.keys[kind], **publisher_options(kind, self.mode)), self.key)

    def announce(self) -> None:
        """Declare this service alive, once its subscribers exist."""
        token = token_key(self.service, self.run, "none" if self.scenario is None else scenario_hash(self.scenario))
        self._declared.append(self.session.liveliness().declare_token(token))

    def event(self, t: float, kind: str, detail: str = "", seq: int = -1, **fields: object) -> None:
        """Publish an Event of this service (`fields`: its other fields, such as `counts`)."""
        message = Event(t=t, source=self.service, kind=kind, detail=detail, seq=seq, **fields)
        self._events.put(CODECS["event"].encode(message))

    def _on_liveliness(self, key: str, present: bool) -> None:
        service, _, schema, scenario = parse_token(key)
        if present and schema != SCHEMA_HASH:
            raise PeerError(f"the {service} of run {self.run} speaks message schema {schema}, this {self.service} "
                            f"speaks {SCHEMA_HASH}: run the same ctm version on both sides")
        if present and self.scenario is not None and scenario not in ("none", scenario_hash(self.scenario)):
            if not self.required:  # before tick 0: refuse to start a run of two experiments
                raise ScenarioMismatch(self._mismatch(service, scenario))
            print(f"{self.service}: ignored a {service} of run {self.run} with another scenario ({scenario})",
                  file=sys.stderr)
            return
        if present:
            self.peers.add(service)
            self.routed = self.routed or bool(list(self.session.info.routers_zid()))
            return
        self.peers.discard(service)
        if service in self.required:
            raise PeerError(self._departure(service))

    def _mismatch(self, service: str, theirs: str) -> str:
        """The first fields in which `service`'s scenario differs from this one's, and both values."""
        replies = [r for r in self.session.get(scenario_key(self.run, service), timeout=SCENARIO_TIMEOUT_S) if r.ok]
        head = f"the {service} of run {self.run} runs another scenario"
        if not replies:
            return f"{head} (hash {theirs}, here {scenario_hash(self.scenario)}); it did not say which"
        found = differences(self.scenario, from_json(replies[0].ok.payload.to_bytes()))
        listed = "; ".join(f"{path}: {ours!r} here, {other!r} in the {service}" for path, ours, other in found[:3])
        more = f"; and {len(found) - 3} more" if len(found) > 3 else ""
        return f"{head}: {listed}{more}. Start every service of a run with the same scenario"

    def _departure(self, service: str) -> str:
        """Why a required peer is gone: it left, or this node lost its links (then it is the link).
        Through a router: the router is gone. Among peers: no link is left while other services were
        still there (a node whose only peer left has lost nothing but the peer). Zenoh drops the
        tokens as it drops a link, not always after: look again for a moment before blaming the peer."""
        deadline = time.monotonic() + LINK_SETTLE_S
        while True:
            info = self.session.info
            routers, peers = list(info.routers_zid()), list(info.peers_zid())
            if (not routers) if self.routed else (not peers and self.peers):
                return (f"lost every Zenoh link, so the {service} of run {self.run} is out of reach: the router "
                        "or the network is gone, not (only) the peer")
            if time.monotonic() >= deadline:
                return f"the {service} of run {self.run} went away"
            time.sleep(0.005)

    def _take(self, deadline: float | None) -> Received | None:
        """The next data message before `deadline` (monotonic s; None: no limit), or None: either
        the time is up, or a liveliness change or a query was handled, so the caller looks again."""
        if self.stopping:
            raise Stopped()
        left = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
        try:
            item = self.inbox.get(timeout=left) if left > 0 else self.inbox.get_nowait()
        except queue.Empty:
            return None
        if item[0] == ALIVE:
            self._on_liveliness(item[1], item[2])
            return None
        if item[0] == QUERY:
            with item[1] as query:
                self._handlers[item[2]](query)
            return None
        return item

    def next(self, timeout: float | None = None) -> Received | None:
        """The next data message (oldest first), or None when none came within `timeout` s."""
        if self._held:
            return self._held.popleft()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            item = self._take(deadline)
            if item is not None:
                return item
            if deadline is not None and time.monotonic() >= deadline and self.inbox.empty():
                return None

    def received(self) -> list[Received]:
        """The data messages already in, oldest first, without waiting or looking at liveliness:
        what a service that is told to stop still owes its output."""
        items = [*self._held, *(self.inbox.get_nowait() for _ in range(self.inbox.qsize()))]
        self._held.clear()
        return [item for item in items if item[0] not in (ALIVE, QUERY)]

    def wait_for(self, services: Sequence[str], timeout: float) -> None:
        """Return once every one of `services` is alive; PeerError naming the missing after `timeout` s.
        Data that arrives meanwhile is kept for `next`."""
        deadline = time.monotonic() + timeout
        while missing := sorted(set(services) - self.peers):
            if time.monotonic() >= deadline:
                raise PeerError(f"no {' and no '.join(missing)} for run {self.run} within {timeout:g} s: "
                                f"is it running, with the same --run and reachable endpoints?")
            item = self._take(deadline)
            if item is not None:
                self._held.append(item)

    def wait_gone(self, service: str, timeout: float) -> bool:
        """Wait until `service` has left (its work is done), dropping late data; False if it is
        still there after `timeout` s."""
        self.required = self.required - {service}
        deadline = time.monotonic() + timeout
        while service in self.peers and time.monotonic() < deadline:
            self._take(deadline)
        return service not in self.peers


def decode(kind: str, payload: bytes) -> tuple[msgspec.Struct | None, str]:
    """(message, "") or (None, why it cannot be decoded); never raises on bad bytes."""
    try:
        return CODECS[kind].decode(payload), ""
    except (msgspec.DecodeError, msgspec.ValidationError) as err:
        return None, f"undecodable {kind}: {err}"


def non_finite_field(message: msgspec.Struct) -> str:
    """The first field of `message` that holds a NaN or an infinity ("" if none)."""
    for name in message.__struct_fields__:
        value = getattr(message, name)
        values = (value,) if isinstance(value, float) else value if isinstance(value, list) else ()
        try:
            if math.isfinite(sum(values)):  # the usual case in one C loop; NaN and ±inf make the sum so
                continue
        except TypeError:  # not numbers (the channels of an Event)
            continue
        if not all(math.isfinite(v) for v in values):
            return name
    return ""


@contextmanager
def open_node(service: str, run: str, mode: str, config: zenoh.Config, key: bytes | None = None,
              scenario: Scenario | None = None) -> Iterator[Node]:
    """A Node whose session is closed on the way out, with SIGTERM/SIGINT turned into `Stopped`."""
    gc.freeze()  # what the service built so far lives all run long: keep it out of the collector's sweeps
    node: Node | None = None
    try:
        with zenoh.open(config) as session:
            node = Node(session, service, run, mode, key, scenario)

            def stop(_signum: int, _frame: object) -> None:
                node.stopping = True

            with on_stop_signals(stop):
                try:
                    yield node
                except ScenarioMismatch:
                    # The peers saw the same mismatch and ask which fields differ: answer them before going.
                    time.sleep(MISMATCH_LINGER_S)
                    raise
    finally:
        if node is not None:
            node.join_answering()
