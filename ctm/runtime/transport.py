"""Zenoh for every ctm service: the one place that builds configs, and the service's node.

Config: built in ctm/runtime/zconfig.py (re-exported here).

Node: a service's session. Zenoh callbacks only push `(kind, payload, receive time, origin)`
into one queue; the service's own loop takes them out and does every put, so no Zenoh call ever
runs inside a callback. With the run's key (common/auth.py) every message the node publishes
carries its seal as the Zenoh attachment, and every message it receives has the Origin its seal
proves, or None (a forgery); one not newer than the newest from its sender on its channel (a
replay) never reaches the service: the node drops it, counts it in `replayed` and says so once
per channel in an Event. A Batch (lockstep: what a sender has for the recorder, several ticks at
once) arrives as the messages it carries, each with the Origin its own seal proves and its own
replay check, as if it had come on its own key; a Batcher makes them. Liveliness tokens of the
run's services arrive in the same queue; a token counts only once its holder has proven the run's
key (the handshake: a query on its scenario queryable with a random nonce, whose reply comes sealed
with the nonce by the token's key), and then keeps `peers` up to date. A token that proves nothing
is ignored and said so; a proven peer with another schema hash, a required peer that goes away, or
SIGTERM ends the service's loop with an exception that carries the message to print.
"""

from __future__ import annotations

import functools
import gc
import json
import math
import operator
import queue
import os
import sys
import threading
import time
import typing
from collections import Counter, deque
from contextlib import contextmanager
from itertools import chain
from typing import Callable, Iterator, Sequence

import msgspec
import zenoh

from ctm.common.auth import COUNTER_BYTES, Freshness, Origin, Sealer, Verifier, new_nonce, seal, verify
from ctm.common.keys import batch_key, batched_key, data_keys, parse_token, scenario_key, token_key, tokens_of_run
from ctm.common.messages import BATCH, BATCH_CODEC, CODECS, SCHEMA_HASH, Batch, Event, Sealed
from ctm.common.scenario import Scenario, ScenarioMismatch, differences, from_json, scenario_hash, to_json
from ctm.runtime.signals import on_stop_signals
from ctm.runtime.zconfig import EMBEDDED, unseen_hint, zenoh_config  # noqa: F401  (the services' one way to a config)

ALIVE = "alive"  # inbox tag of a liveliness change, beside the message kinds
QUERY = "query"  # inbox tag of a query to one of the node's queryables: (QUERY, query, its key expression)
PROOF = "proof"  # inbox tag of a handshake reply: (PROOF, token key, nonce, payload, attachment)
UNPROVEN = "unproven"  # inbox tag of a handshake's end: (UNPROVEN, token key, nonce)
UNSIGNED = Origin("", -1)  # what a node without a key takes every message to come from
POLL_S = 0.2  # how often a blocked loop looks at the stop flag
SCENARIO_TIMEOUT_S = 5.0  # how long to wait for a peer to say which scenario it runs
# A token can arrive a moment before its holder's queryable is known here: a handshake that found
# no queryable at all is asked again, this often and this far apart, before the token is ignored.
HANDSHAKE_TRIES, HANDSHAKE_RETRY_S = 10, 0.1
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


Received = tuple[str, bytes, int, Origin | None]  # (message kind, payload, perf_counter_ns at receipt, origin)
# How many ticks a lockstep Batch holds: one put instead of that many per batched kind, and what a
# recorder killed mid-run loses beyond its open chunk.
BATCH_TICKS = 50


class Signed:
    """A publisher whose every payload carries its seal (none without a key)."""

    def __init__(self, publisher: zenoh.Publisher, sealer: Sealer | None) -> None:
        self.publisher, self.sealer = publisher, sealer

    def put(self, payload: bytes) -> bytes:
        """Put `payload`; returns its seal (b"" without a key)."""
        sealed = None if self.sealer is None else self.sealer.seal(payload)
        self.publisher.put(payload, attachment=sealed)
        return sealed or b""


class Batcher:
    """Lockstep: what one sender has for the recorder, each message with its seal for its own key
    (as put there, or made for it alone: `publisher`), put together as one Batch every `ticks`
    ticks and when flushed (the run's end, its abort, a signal)."""

    def __init__(self, node: Node, ticks: int = BATCH_TICKS) -> None:
        self.node, self.ticks = node, ticks
        self._out = node.publisher(BATCH)
        self._messages: list[Sealed] = []
        self._since = 0

    def publisher(self, kind: str) -> Batched:
        """A publisher of `kind` whose messages go only into the Batches."""
        return Batched(self, kind, None if self.node.key is None else self.node.sealer(kind))

    def add(self, kind: str, payload: bytes, seal: bytes) -> None:
        self._messages.append(Sealed(kind=kind, payload=payload, seal=seal))

    def tick(self) -> None:
        """One tick's messages are in: the Batch goes once it holds `ticks` of them."""
        self._since += 1
        if self._since >= self.ticks:
            self.flush()

    def flush(self) -> None:
        if self._messages:
            self._out.put(BATCH_CODEC.encode(Batch(messages=self._messages)))
        self._messages, self._since = [], 0


class Batched:
    """A publisher of one kind whose messages go into a Batcher's next Batch."""

    def __init__(self, batcher: Batcher, kind: str, sealer: Sealer | None) -> None:
        self.batcher, self.kind, self.sealer = batcher, kind, sealer

    def put(self, payload: bytes) -> bytes:
        """Seal `payload` and keep it for the next Batch; returns its seal (b"" without a key)."""
        sealed = b"" if self.sealer is None else self.sealer.seal(payload)
        self.batcher.add(self.kind, payload, sealed)
        return sealed


class Node:
    """One service of one run on its Zenoh session (see the module's docstring)."""

    def __init__(self, session: zenoh.Session, service: str, run: str, mode: str, key: bytes | None,
                 scenario: Scenario | None) -> None:
        self.session = session
        self.key = key  # None: nothing signed, everything taken as authentic (tests, tools)
        self._verifier = None if key is None else Verifier(key)
        self.scenario = scenario  # None: a tool that is not part of the run's experiment
        self.service = service
        self.run = run
        self.mode = mode
        self.keys = data_keys(run) | {BATCH: batch_key(run)}
        self._kind_of = {key: kind for kind, key in self.keys.items()}
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.peers: set[str] = set()
        self.token = token_key(service, run, "none" if scenario is None else scenario_hash(scenario))
        self._proving: dict[str, int] = {}  # token key → the nonce its handshake asks to be sealed with
        self._proven: set[str] = set()  # token keys whose holders proved the run's key
        self._answered: set[str] = set()  # tokens being proven whose handshake had a reply (right or wrong)
        self._tries: Counter[str] = Counter()  # token key → handshakes sent
        self._retries: deque[tuple[float, str]] = deque()  # (when, token key) of handshakes to ask again
        self.refused: dict[str, str] = {}  # service → why its token (the last refused) did not count
        self.freshness = Freshness()
        self.replayed: Counter[str] = Counter()  # message kind → replays dropped
        self.routed = False  # the run's services reach this one through a router
        self.zenoh_mode = "peer"  # the session's Zenoh mode (open_node sets it from the config)
        self.required: frozenset[str] = frozenset()
        self.stopping = False
        self._held: deque[Received] = deque()
        self._handlers: dict[str, Callable[[zenoh.Query], None]] = {}
        self._answering: list[threading.Thread] = []
        self._declared = [session.liveliness().declare_subscriber(tokens_of_run(run), self._on_token, history=True)]
        self._events = self.publisher("event")
        # Every node answers the handshake; a tool outside the experiment (no scenario) with `null`.
        self._serve(scenario_key(run, service), b"null" if scenario is None else to_json(scenario))

    # Callbacks: no Zenoh calls here, only the queue.
    def _on_sample(self, sample: zenoh.Sample) -> None:
        received = time.perf_counter_ns()
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        attachment = None if sample.attachment is None else sample.attachment.to_bytes()
        origin = UNSIGNED if self._verifier is None else self._verifier.verify(key, payload, attachment)
        self.inbox.put((self._kind_of.get(key, key), payload, received, origin))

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

    def _serve(self, key_expr: str, payload: bytes) -> None:
        """Answer every query on `key_expr` with `payload`, sealed by this node's token key with the
        query's nonce (its 8-byte payload; 0 without), from a thread of its own: two services that
        ask each other at once (each from its loop) must not wait for each other's loop."""
        queryable = self.session.declare_queryable(key_expr)
        self._declared.append(queryable)

        def answer() -> None:
            for query in queryable:  # ends when the queryable goes with the session
                with query:
                    asked = b"" if query.payload is None else query.payload.to_bytes()
                    nonce = int.from_bytes(asked, "big") if len(asked) == COUNTER_BYTES else 0
                    sealed = None if self.key is None else seal(self.key, key_expr, self.token, nonce, payload)
                    query.reply(key_expr, payload, attachment=sealed)

        thread = threading.Thread(target=answer, daemon=True, name=f"answers {key_expr}")
        thread.start()
        self._answering.append(thread)

    def offer_batched(self, kinds: Sequence[str]) -> None:
        """Say, to whoever asks (the recorder, before it subscribes), that this service sends its
        messages of `kinds` in Batches (each message of them, too, put on its own key or not)."""
        self._serve(batched_key(self.run, self.service), json.dumps(list(kinds)).encode())

    def batched_by(self, service: str, timeout: float = SCENARIO_TIMEOUT_S) -> frozenset[str]:
        """The kinds the run's proven `service` sends in Batches, by its sealed answer; none if it
        does not answer (a service of your own need not batch) or the answer proves nothing."""
        key_expr, nonce = batched_key(self.run, service), new_nonce()
        tokens = {token for token in self._proven if parse_token(token).service == service}
        replies = self.session.get(key_expr, payload=nonce.to_bytes(COUNTER_BYTES, "big"), target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
        for reply in replies:  # from every queryable there: a stranger's cannot hide the service's
            if reply.ok is None:
                continue
            payload = reply.ok.payload.to_bytes()
            attachment = None if reply.ok.attachment is None else reply.ok.attachment.to_bytes()
            origin = UNSIGNED if self.key is None else verify(self.key, key_expr, payload, attachment)
            if origin is UNSIGNED or (origin is not None and origin.sender in tokens and origin.counter == nonce):
                try:
                    return frozenset(str(kind) for kind in json.loads(payload))
                except (ValueError, TypeError):
                    continue
        return frozenset()

    def join_answering(self, timeout: float = 2.0) -> None:
        """Wait for the answering threads, once the session is closed: one still leaving Zenoh's
        recv while the interpreter finalises is killed inside Rust, which aborts the process."""
        for thread in self._answering:
            thread.join(timeout)

    def sealer(self, kind: str) -> Sealer:
        """What seals this service's messages of `kind` (a node with a key only)."""
        return Sealer(self.key, self.keys[kind], self.service)

    def publisher(self, kind: str) -> Signed:
        sealer = None if self.key is None else self.sealer(kind)
        return Signed(self.session.declare_publisher(self.keys[kind], **publisher_options(kind, self.mode)), sealer)

    def verify_query(self, query: zenoh.Query, channel: str) -> Origin | None:
        """Who sealed `query` to `channel` (UNSIGNED without a key), or None: not the run's key."""
        if self.key is None:
            return UNSIGNED
        payload = b"" if query.payload is None else query.payload.to_bytes()
        return verify(self.key, channel, payload, None if query.attachment is None else query.attachment.to_bytes())

    def reply(self, query: zenoh.Query, channel: str, payload: bytes, counter: int) -> None:
        """Answer `query` on `channel`, sealed by this service with the query's `counter`."""
        sealed = None if self.key is None else seal(self.key, channel, self.service, counter, payload)
        query.reply(channel, payload, attachment=sealed)

    def announce(self) -> None:
        """Declare this service alive, once its subscribers exist."""
        self._declared.append(self.session.liveliness().declare_token(self.token))

    def event(self, t: float, kind: str, detail: str = "", seq: int = -1, **fields: object) -> None:
        """Publish an Event of this service (`fields`: its other fields, such as `counts`)."""
        message = Event(t=t, source=self.service, kind=kind, detail=detail, seq=seq, **fields)
        self._events.put(CODECS["event"].encode(message))

    def _on_liveliness(self, key: str, present: bool) -> None:
        """A token came or went: one that comes is asked to prove the run's key before it counts."""
        service = parse_token(key).service
        if present:
            if key not in self._proven and key not in self._proving:
                self._handshake(key, service)
            return
        self._proving.pop(key, None)
        self._tries.pop(key, None)
        if key not in self._proven:
            return  # a stranger's token went: it never counted
        self._proven.discard(key)
        if any(parse_token(other).service == service for other in self._proven):
            return
        self.peers.discard(service)
        if service in self.required:
            raise PeerError(self._departure(service))

    def _handshake(self, key: str, service: str) -> None:
        """Ask the holder of token `key` to seal its scenario with a new nonce."""
        nonce = new_nonce()
        self._proving[key] = nonce
        self._tries[key] += 1
        self.session.get(
            scenario_key(self.run, service), payload=nonce.to_bytes(COUNTER_BYTES, "big"),
            target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=SCENARIO_TIMEOUT_S,
            handler=zenoh.handlers.Callback(lambda reply: self._on_proof(key, nonce, reply),
                                            lambda: self.inbox.put((UNPROVEN, key, nonce))))

    def _on_proof(self, key: str, nonce: int, reply: zenoh.Reply) -> None:
        """A handshake reply (a callback: only the queue)."""
        if reply.ok is not None:
            attachment = None if reply.ok.attachment is None else reply.ok.attachment.to_bytes()
            self.inbox.put((PROOF, key, nonce, reply.ok.payload.to_bytes(), attachment))

    def _proof(self, key: str, nonce: int, payload: bytes, attachment: bytes | None) -> None:
        """A reply to the handshake of token `key`: if sealed by that token's key with its nonce, the
        peer counts, once its schema and scenario are this service's."""
        service, _, schema, theirs = parse_token(key)
        if self._proving.get(key) != nonce:
            return  # already proven, or its token went meanwhile
        if self.key is not None:
            origin = verify(self.key, scenario_key(self.run, service), payload, attachment)
            if origin is None:
                self._answered.add(key)  # someone without the run's key answered
                return
            if origin != Origin(key, nonce):
                return  # another holder of the key (the service's own token is not this one)
        del self._proving[key]
        self._answered.discard(key)
        if schema != SCHEMA_HASH:
            raise PeerError(f"the {service} of run {self.run} speaks message schema {schema}, this {self.service} "
                            f"speaks {SCHEMA_HASH}: run the same ctm version on both sides")
        if self.scenario is not None and theirs not in ("none", scenario_hash(self.scenario)):
            if not self.required:  # before tick 0: refuse to start a run of two experiments
                raise ScenarioMismatch(self._mismatch(service, payload))
            print(f"{self.service}: ignored a {service} of run {self.run} with another scenario ({theirs})",
                  file=sys.stderr)
            return
        self._proven.add(key)
        self.peers.add(service)
        self.routed = self.routed or bool(list(self.session.info.routers_zid()))

    def _unproven(self, key: str, nonce: int) -> None:
        """The handshake of token `key` is over without a proof: asked again if nothing answered at
        all (the holder's queryable may not be known here yet), else the token is ignored, said so."""
        if self._proving.get(key) != nonce:
            return  # proven, or its token went
        answered = key in self._answered
        if not answered and self._tries[key] < HANDSHAKE_TRIES:
            self._retries.append((time.monotonic() + HANDSHAKE_RETRY_S, key))
            return
        del self._proving[key]
        self._answered.discard(key)
        service = parse_token(key).service
        why = (f"its handshake reply fails its authenticator: does the {service} hold this run's key?" if answered
               else "its holder did not answer the handshake with the run's key (a stranger?)")
        self.refused[service] = why
        message = f"ignored the {service} token {key} of run {self.run}: {why}"
        print(f"{self.service}: {message}", file=sys.stderr, flush=True)
        self.event(0.0, "ignored", message)

    def _retry_handshakes(self) -> None:
        while self._retries and self._retries[0][0] <= time.monotonic():
            _, key = self._retries.popleft()
            if key in self._proving:
                self._handshake(key, parse_token(key).service)

    def _mismatch(self, service: str, theirs: bytes) -> str:
        """The first fields in which `service`'s scenario (its JSON) differs from this one's, and both values."""
        head = f"the {service} of run {self.run} runs another scenario"
        try:
            found = differences(self.scenario, from_json(theirs))
        except (msgspec.DecodeError, msgspec.ValidationError):
            return f"{head} (here {scenario_hash(self.scenario)}); it did not say which"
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

    def _take(self, deadline: float | None) -> list[Received]:
        """The data messages of the next arrival before `deadline` (monotonic s; None: no limit): one,
        a Batch's, or none: the time is up, a replay was dropped, or a liveliness change or a query
        was handled, so the caller looks again."""
        if self.stopping:
            raise Stopped()
        if self._retries:
            self._retry_handshakes()
        left = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
        try:
            item = self.inbox.get(timeout=left) if left > 0 else self.inbox.get_nowait()
        except queue.Empty:
            return []
        if item[0] == ALIVE:
            self._on_liveliness(item[1], item[2])
            return []
        if item[0] == PROOF:
            self._proof(*item[1:])
            return []
        if item[0] == UNPROVEN:
            self._unproven(item[1], item[2])
            return []
        if item[0] == QUERY:
            with item[1] as query:
                self._handlers[item[2]](query)
            return []
        return self._data(item)

    def _data(self, item: Received) -> list[Received]:
        """What of a data message reaches the service: nothing if it is a replay; an authentic
        Batch's messages, each admitted on its own; else the message itself."""
        if not self._admitted(item):
            return []
        if item[0] != BATCH or item[3] is None:
            return [item]  # a forged Batch too: the service counts it, unopened
        try:
            batch = BATCH_CODEC.decode(item[1])
        except (msgspec.DecodeError, msgspec.ValidationError):
            return [item]  # for the service to report
        return [inner for inner in self._unbatched(batch, item[2]) if self._admitted(inner)]

    def _unbatched(self, batch: Batch, received: int) -> list[Received]:
        """A Batch's messages, at its arrival, each with the Origin its own seal proves for its own key
        (or None)."""
        verify = None if self._verifier is None else self._verifier.verify
        return [(m.kind, m.payload, received,
                 UNSIGNED if verify is None else verify(self.keys[m.kind], m.payload, m.seal)) for m in batch.messages]

    def _admitted(self, item: Received) -> bool:
        """Whether a data message reaches the service: a forgery does (the service counts it), a
        replay does not (counted here, said once per channel)."""
        kind, origin = item[0], item[3]
        if origin is None or origin is UNSIGNED or self.freshness.fresh(kind, origin):
            return True
        self.replayed[kind] += 1
        if self.replayed[kind] == 1:
            self.event(0.0, "replayed", f"a {kind} of the {origin.sender} already received (its message "
                                        f"{origin.counter}): dropped (any more are counted)")
        return False

    def replay_tally(self) -> str:
        """What this node dropped as replays ("" if nothing)."""
        return ", ".join(f"{n} {kind}" for kind, n in sorted(self.replayed.items()))

    def next(self, timeout: float | None = None) -> Received | None:
        """The next data message (oldest first), or None when none came within `timeout` s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._held:
            self._held.extend(self._take(deadline))
            if not self._held and deadline is not None and time.monotonic() >= deadline and self.inbox.empty():
                return None
        return self._held.popleft()

    def received(self) -> list[Received]:
        """The data messages already in, oldest first, without waiting or looking at liveliness:
        what a service that is told to stop still owes its output."""
        arrived = [self.inbox.get_nowait() for _ in range(self.inbox.qsize())]
        items = [*self._held, *(inner for item in arrived if item[0] not in (ALIVE, QUERY, PROOF, UNPROVEN)
                                for inner in self._data(item))]
        self._held.clear()
        return items

    def wait_for(self, services: Sequence[str], timeout: float) -> None:
        """Return once every one of `services` is alive; PeerError naming the missing after `timeout` s.
        Data that arrives meanwhile is kept for `next`."""
        deadline = time.monotonic() + timeout
        while missing := sorted(set(services) - self.peers):
            if time.monotonic() >= deadline:
                refused = "; ".join(f"a {service}'s token was ignored: {self.refused[service]}"
                                    for service in missing if service in self.refused)
                raise PeerError(f"no {' and no '.join(missing)} for run {self.run} within {timeout:g} s: " + (
                    refused or unseen_hint(self.session, self.zenoh_mode)
                    or "is it running, with the same --run and reachable endpoints?"))
            self._held.extend(self._take(deadline))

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


def _values_of(names: tuple[str, ...]) -> Callable[[msgspec.Struct], tuple]:
    """The values of the fields `names` of a message, as a tuple, in one C call where there are two or more."""
    if len(names) >= 2:
        return operator.attrgetter(*names)
    return lambda message: tuple(getattr(message, name) for name in names)


def _float_kind(annotation: object) -> str:
    """"list" for list[float], "float" for float (either | None), "" for anything else."""
    types = (annotation, *typing.get_args(annotation))
    return "list" if list[float] in types else "float" if float in types else ""


@functools.cache
def _float_fields(kind: type[msgspec.Struct]) -> tuple[tuple[str, ...], Callable, Callable]:
    """The fields of `kind` that its schema types as floats, in its order; what reads those that are
    lists of floats, and those that are single floats."""
    kinds = {field.name: _float_kind(field.type) for field in msgspec.structs.fields(kind)}
    lists = tuple(name for name, found in kinds.items() if found == "list")
    scalars = tuple(name for name, found in kinds.items() if found == "float")
    return tuple(name for name, found in kinds.items() if found), _values_of(lists), _values_of(scalars)


def non_finite_field(message: msgspec.Struct) -> str:
    """The first field of `message` that holds a NaN or an infinity ("" if none)."""
    names, lists, scalars = _float_fields(type(message))
    # The usual case in one sum in C, which NaN and ±inf make non-finite (an overflow too: the loop clears it).
    if math.isfinite(sum(chain.from_iterable(filter(None, lists(message)))) + sum(filter(None, scalars(message)))):
        return ""
    for name in names:
        value = getattr(message, name)
        if not all(math.isfinite(v) for v in (value if isinstance(value, list) else (value or 0.0,))):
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
            node.zenoh_mode = json.loads(config.get_json("mode"))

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
