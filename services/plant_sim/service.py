"""The plant process: the core's PlantSide behind Zenoh, in lockstep or on the wall clock.

Lockstep makes the calls of `run_inproc`, in its order: observe, publish State k, wait for
Torque k, apply it through the DelayLine. MessagePack carries float64 exactly, so a lockstep run
over Zenoh reproduces the in-process run bit for bit.

Realtime ticks at absolute times t0 + kT (`wait_until`: sleep, then spin the last 0.5 ms; no
drift however long the run). At tick k it applies the newest Torque of seq k − 1 that has
arrived, or passes None so that the gateway holds the last torque and counts a miss. The round
trip of tick k (State k published → Torque k received, stamped in the Zenoh callback) goes into
State k + 1.
"""

from __future__ import annotations

import sys
import time

import zenoh

from common.keys import rearm_key
from common.loop import DelayLine, PlantSide
from common.messages import CODECS, State, Torque, Truth
from common.scenario import Scenario
from ctm.clock import wait_until
from ctm.scheduling import tighten_timer_slack
from ctm.transport import QUERY, Node, PeerError, Stopped, decode, open_node

PROGRESS_S = 0.5
# A Torque's arrival is stamped by the Zenoh callback, which needs the GIL: make the loop's
# computing hand it over within 0.1 ms instead of Python's default 5 ms.
SWITCH_S = 1e-4
FINISH_TIMEOUT_S = 30.0  # how long the plant waits for the recorder to finalise the log


class Outputs:
    """The plant's publishers and encoders, made once."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self._state = node.publisher("state")
        self._truth = node.publisher("truth")
        self._encode_state = CODECS["state"].encode
        self._encode_truth = CODECS["truth"].encode

    def state(self, state: State) -> int:
        """Publish `state`; returns when it left (perf_counter ns), the start of its round trip."""
        payload = self._encode_state(state)
        sent = time.perf_counter_ns()
        self._state.put(payload)
        return sent

    def truth(self, truth: Truth, events: list[tuple[str, str]]) -> None:
        self._truth.put(self._encode_truth(truth))
        self.events(truth.t, truth.seq, events)

    def events(self, t: float, seq: int, events: list[tuple[str, str]]) -> None:
        for kind, detail in events:
            self.node.event(t, kind, detail, seq)


class Progress:
    """A `progress <tick> <ticks>` line on stdout every PROGRESS_S, which the launcher shows as a bar."""

    def __init__(self, steps: int, enabled: bool) -> None:
        self.steps = steps
        self.due = 0.0 if enabled else float("inf")

    def __call__(self, k: int) -> None:
        now = time.monotonic()
        if now >= self.due:
            print(f"progress {k} {self.steps}", flush=True)
            self.due = now + PROGRESS_S


def rearm(query: zenoh.Query, plant: PlantSide, out: Outputs) -> None:
    """Answer `ctm arm`: leave the safe state if the gateway is in it, and say what was done."""
    with query:
        if plant.gateway.safe:
            plant.gateway.rearm()
            out.events(plant.t, plant.k, [("rearmed", f"re-armed at tick {plant.k}")])
            query.reply(query.key_expr, f"re-armed at tick {plant.k}".encode())
        else:
            query.reply_err(f"not in the safe state (tick {plant.k}): nothing to re-arm".encode())


def torque_for(node: Node, plant: PlantSide, out: Outputs, seq: int, timeout: float) -> Torque:
    """Lockstep: Torque `seq`. Anything else that arrives meanwhile is rejected and reported."""
    while True:
        item = node.next(timeout)
        if item is None:
            raise PeerError(f"no Torque {seq} from the controller of run {node.run} within {timeout:g} s")
        if item[0] == QUERY:
            rearm(item[1], plant, out)
            continue
        torque, why = decode("torque", item[1])
        if torque is not None and torque.seq != seq:
            why = f"Torque {torque.seq} while Torque {seq} was awaited"
        if not why:
            return torque
        out.events(plant.t, seq, [plant.gateway.reject(why)])


def run_lockstep(node: Node, plant: PlantSide, out: Outputs, progress: Progress, timeout: float) -> dict[str, int]:
    line = DelayLine(plant.delay)
    while not plant.done:
        state = plant.observe()
        out.state(state)
        torque = torque_for(node, plant, out, state.seq, timeout)
        truth, events = plant.apply(line.push(torque))
        out.truth(truth, events)
        progress(plant.k)
    return {}


def due_torque(node: Node, plant: PlantSide, out: Outputs, due: int) -> tuple[Torque | None, int, int]:
    """Realtime: of everything that arrived since the last tick, the newest Torque of seq `due`, its
    arrival time, and how many Torques came too late to be used."""
    chosen, received, late = None, 0, 0
    while (item := node.next(0)) is not None:
        if item[0] == QUERY:
            rearm(item[1], plant, out)
            continue
        torque, why = decode("torque", item[1])
        if torque is None:
            out.events(plant.t, plant.k, [plant.gateway.reject(why)])
        elif torque.seq == due:
            chosen, received = torque, item[2]
        elif torque.seq < due:
            late += 1
        else:
            out.events(plant.t, plant.k, [plant.gateway.reject(f"Torque {torque.seq} ahead of tick {plant.k}")])
    return chosen, received, late


def run_realtime(node: Node, plant: PlantSide, out: Outputs, progress: Progress) -> dict[str, int]:
    """The ticks on the wall clock. Returns how many Torques arrived too late (`late`) and how many
    ticks the plant itself started more than half a period late (`overrun`: it lost the clock)."""
    period = round(plant.scenario.period * 1e9)
    sys.setswitchinterval(SWITCH_S)
    tighten_timer_slack()
    start = time.perf_counter_ns() + period
    sent, late, overrun = 0, 0, 0
    while not plant.done:
        overrun += wait_until(start + plant.k * period) > period // 2
        torque, received, stale = due_torque(node, plant, out, plant.k - 1)
        late += stale
        rtt_us = None if torque is None else (received - sent) / 1e3  # `sent`: State k − 1
        sent = out.state(plant.observe(rtt_us))
        truth, events = plant.apply(torque)
        out.truth(truth, events)
        progress(plant.k)
    return {"late": late, "overrun": overrun}


def leave_after_the_recorder(node: Node) -> None:
    """Wait until the recorder has finalised the log (it leaves then), so that it gets the closing
    Event: the removal of this plant's token can overtake the Event on the way, and a recorder
    that saw its plant go first would finalise without it (seen, after a killed controller). A
    signal that stopped the run is not held against the wait; a second one cuts it short."""
    node.required, node.stopping = frozenset(), False
    if not node.wait_gone("recorder", FINISH_TIMEOUT_S):
        print(f"plant: the recorder of run {node.run} did not finish within {FINISH_TIMEOUT_S:g} s", file=sys.stderr)


def main(scenario: Scenario, config: zenoh.Config, run: str, peer_timeout: float = 10.0,
         progress: bool = False) -> None:
    """Serve one run as its plant. `peer_timeout` bounds the wait for the controller and the
    recorder at the start and, in lockstep, for each Torque."""
    plant = PlantSide(scenario)
    with open_node("plant", run, scenario.clock.mode, config) as node:
        node.subscribe(node.keys["torque"])
        node.answer(rearm_key(run))
        out = Outputs(node)
        node.announce()
        node.wait_for(("controller", "recorder"), peer_timeout)
        node.required = frozenset({"controller", "recorder"})
        node.event(0.0, "start", f"{plant.steps} ticks, {scenario.clock.mode}", seq=0)
        ticks = Progress(plant.steps, progress)
        try:
            if scenario.clock.mode == "lockstep":
                loop = run_lockstep(node, plant, out, ticks, peer_timeout)
            else:
                loop = run_realtime(node, plant, out, ticks)
        except (PeerError, Stopped) as err:
            node.event(plant.t, "aborted", str(err) or "stopped by a signal", plant.k, dict(plant.gateway.counts))
            leave_after_the_recorder(node)
            raise
        node.event(plant.t, "end", f"{plant.k} ticks", plant.k, {**plant.gateway.counts, **loop})
        leave_after_the_recorder(node)
