"""The plant process: the gateway runtime, with any drive behind it (`ctm serve plant`).

It owns the loop and calls the drive (see common/drive.py for what it guarantees a drive).

Lockstep (drives that can step) makes the calls of `run_inproc`, in its order: observe, publish
State k, wait for Torque k, apply it through the DelayLine. MessagePack carries float64 exactly,
so a lockstep run over Zenoh reproduces the in-process run bit for bit.

Realtime ticks at absolute times t0 + kT on the wall clock (`wait_until`: sleep, then spin the
last 0.2 ms; no drift however long the run), or at the drive's own cycles where it has a clock.
At tick k it reads the drive, takes the newest Torque of seq k − 1 that has arrived (or passes
None, so that the gateway holds the last torque and counts a miss), publishes State k and passes
the torque to the drive. The round trip of tick k (State k published → Torque k received, stamped
in the Zenoh callback) goes into State k + 1.

After the last tick the drive's stop() brings the arm to rest before the `end` Event; a fault
there makes the closing Event `aborted` instead. A drive method that raises ends the run: the
runtime asks the drive once more to hold, then for its stop(), publishes an `aborted` Event naming
the drive, the method and the error (and what its stop found), closes it and exits 1 (2 where the
drive found the scenario wrong for its hardware before tick 0). A run
that ends otherwise before its last tick (a peer or the link lost, a signal) leaves the drive
held too, before it is closed.
"""

from __future__ import annotations

import json
import os
import sys
import time

import zenoh

from ctm.common.drive import Drive, DriveFault, Reading
from ctm.common.keys import rearm_key
from ctm.common.loop import DelayLine, PlantSide
from ctm.common.messages import CODECS, TICK_KINDS, State, Torque, Truth
from ctm.common.scenario import Scenario, ScenarioError
from ctm.common.setup import robot_of
from ctm.runtime.clock import wait_until
from ctm.runtime.scheduling import tighten_timer_slack
from ctm.runtime.transport import Batcher, Node, PeerError, Stopped, decode, open_node
from ctm.services.gateway.drives import open_drive

PROGRESS_S = 0.5
# A Torque's arrival is stamped by the Zenoh callback, which needs the GIL: make the loop's
# computing hand it over within 0.1 ms instead of Python's default 5 ms.
SWITCH_S = 1e-4
FINISH_TIMEOUT_S = 30.0  # how long the plant waits for the recorder to finalise the log
# A re-arm request is sealed with its wall-clock time (ns): one older than the newest taken, or this
# far from the plant's clock, is a replay or stale, and refused.
REARM_WINDOW_S = 30.0
KEY_GRACE_S = 1.0  # how long every Torque may fail its seal, none passing, before the plant names the key


class KeyWatch:
    """Whether the controller holds the run's key at all: Torques keep coming, and not one since the
    run began has passed its seal (a controller given another key, or sealing wrongly), for KEY_GRACE_S."""

    def __init__(self) -> None:
        self.valid_seen = False
        self.forged, self.since = 0, None

    def saw(self, authentic: bool) -> None:
        if authentic:
            self.valid_seen = True
        elif not self.valid_seen:
            self.forged += 1
            self.since = self.since or time.monotonic()

    def wait(self, timeout: float) -> float:
        """`timeout`, cut to what is left of the grace while only forged Torques have come."""
        if self.valid_seen or self.since is None:
            return timeout
        return max(0.0, min(timeout, self.since + KEY_GRACE_S - time.monotonic()))

    def check(self, run: str) -> None:
        if not self.valid_seen and self.since is not None and time.monotonic() - self.since >= KEY_GRACE_S:
            raise PeerError(f"the controller's Torques fail their authenticator: does it hold the key of run {run}? "
                            f"({self.forged} Torque{'s' * (self.forged != 1)} without a valid seal in {KEY_GRACE_S:g} "
                            "s, none with one)")


class Supervised:
    """The drive, with every exception of its methods turned into a DriveFault that names it."""

    def __init__(self, drive: Drive, name: str) -> None:
        self.drive, self.name = drive, name
        self.joints, self.torque_limit = drive.joints, drive.torque_limit
        self.latency, self.has_truth, self.owns_clock = drive.latency, drive.has_truth, drive.owns_clock

    def _call(self, method: str, *args):
        try:
            return getattr(self.drive, method)(*args)
        except ScenarioError:  # the drive finds the scenario wrong for its hardware (units, limits): exit 2
            raise
        except Exception as err:  # whatever the drive raises stops the run, cleanly and named
            raise DriveFault(f"drive {self.name}: {method}() raised {type(err).__name__}: {err}") from err

    def enable(self) -> None:
        self._call("enable")

    def read(self) -> Reading:
        return self._call("read")

    def write(self, tau) -> None:
        self._call("write", tau)

    def hold(self):
        return self._call("hold")

    def ground_truth(self):
        return self._call("ground_truth")

    def stop(self) -> None:
        self._call("stop")

    def notes(self) -> list[str]:
        return self._call("notes")

    def close(self) -> None:
        self._call("close")


class Outputs:
    """The plant's publishers and encoders, made once. In lockstep what the recorder reads goes in
    Batches (transport.Batcher), one put every BATCH_TICKS ticks: Truth, which only the recorder
    reads, and each State as it was put for the controller (the recorder, told so, does not
    subscribe to State then)."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self._state = node.publisher("state")
        self._batch = Batcher(node) if node.mode == "lockstep" else None
        self._truth = node.publisher("truth") if self._batch is None else self._batch.publisher("truth")
        if self._batch is not None:
            node.offer_batched(("state", "truth"))
        self._encode_state = CODECS["state"].encode
        self._encode_truth = CODECS["truth"].encode

    def state(self, state: State) -> int:
        """Publish `state`; returns when it left (perf_counter ns), the start of its round trip."""
        payload = self._encode_state(state)
        sent = time.perf_counter_ns()
        sealed = self._state.put(payload)
        if self._batch is not None:
            self._batch.add("state", payload, sealed)
        return sent

    def truth(self, t: float, seq: int, truth: Truth | None, events: list[tuple[str, str]]) -> None:
        """Tick `seq`'s Truth and Events: the end of what the plant sends of a tick."""
        if truth is not None:
            self._truth.put(self._encode_truth(truth))
        self.events(t, seq, events)
        if self._batch is not None:
            self._batch.tick()

    def flush(self) -> None:
        """Send what waits in the Batch: before the run's closing Event, which the log ends with."""
        if self._batch is not None:
            self._batch.flush()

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
            try:
                print(f"progress {k} {self.steps}", flush=True)
            except OSError:  # whoever read the lines is gone: the run goes on without them
                sys.stdout = open(os.devnull, "w")
                self.due = float("inf")
                return
            self.due = now + PROGRESS_S


class Rearm:
    """Answers `ctm arm` on `ctm/<run>/rearm`: a request sealed with the run's key and its wall-clock
    time, whose JSON payload says who asks (`{"who": …}`). The reply, sealed with the request's
    counter, is JSON `{"rearmed": bool, "tick": int, "detail": str}`: the tick it re-armed at, or why
    not (refused, not in the safe state, the run over)."""

    def __init__(self, node: Node, plant: PlantSide, out: Outputs) -> None:
        self.node, self.plant, self.out = node, plant, out
        self.channel = rearm_key(node.run)
        self.newest = 0  # the counter of the newest request taken
        self.ended = False  # the run is over: nothing to re-arm any more
        self.refused = 0

    def __call__(self, query: zenoh.Query) -> None:
        origin = self.node.verify_query(query, self.channel)
        if origin is None:
            self.refused += 1
            if self.refused == 1:
                self.out.events(self.plant.t, self.plant.k, [("refused", "a re-arm request without the run's "
                                                                         "authenticator: refused (any more too)")])
            return self._answer(query, 0, False, "refused: the request does not prove this run's key")
        why = self._refusal(origin.counter)
        if why:
            return self._answer(query, origin.counter, False, why)
        self.newest = origin.counter
        who = self._who(query)
        plant, gateway = self.plant, self.plant.gateway
        if self.ended:
            return self._answer(query, origin.counter, False, f"the run is over (ended at tick {plant.k})")
        if gateway is None or not gateway.safe:
            return self._answer(query, origin.counter, False,
                                f"not in the safe state (tick {plant.k}): nothing to re-arm")
        plant.drive.enable()
        gateway.rearm()
        self.out.events(plant.t, plant.k, [("rearmed", f"re-armed at tick {plant.k}, asked by {who}")])
        self._answer(query, origin.counter, True, f"re-armed at tick {plant.k}")

    def _refusal(self, counter: int) -> str:
        if self.node.key is None:
            return ""
        if counter <= self.newest:
            return "refused: a replayed request (not newer than one already taken)"
        skew = abs(time.time_ns() - counter) / 1e9
        if skew > REARM_WINDOW_S:
            return f"refused: the request's time is {skew:.0f} s from the plant's clock (at most {REARM_WINDOW_S:g})"
        return ""

    @staticmethod
    def _who(query: zenoh.Query) -> str:
        try:
            who = json.loads(b"" if query.payload is None else query.payload.to_bytes())["who"]
        except (ValueError, TypeError, KeyError):
            return "an unnamed holder of the run's key"
        return str(who)[:200]

    def _answer(self, query: zenoh.Query, counter: int, rearmed: bool, detail: str) -> None:
        payload = json.dumps({"rearmed": rearmed, "tick": self.plant.k, "detail": detail}).encode()
        self.node.reply(query, self.channel, payload, counter)


def torque_for(node: Node, plant: PlantSide, out: Outputs, seq: int, timeout: float, keys: KeyWatch) -> Torque:
    """Lockstep: Torque `seq`. Anything else that arrives meanwhile is rejected and reported."""
    while True:
        item = node.next(keys.wait(timeout))
        keys.check(node.run)
        if item is None:
            raise PeerError(f"no Torque {seq} from the controller of run {node.run} within {timeout:g} s")
        keys.saw(bool(item[3]))
        if not item[3]:
            out.events(plant.t, seq, plant.gateway.forged(f"a Torque while Torque {seq} was awaited"))
            continue
        torque, why = decode("torque", item[1])
        if torque is not None and torque.seq != seq:
            why = f"Torque {torque.seq} while Torque {seq} was awaited"
        if not why:
            return torque
        out.events(plant.t, seq, [plant.gateway.reject(why)])


def run_lockstep(node: Node, plant: PlantSide, out: Outputs, progress: Progress, timeout: float) -> dict[str, int]:
    line, keys = DelayLine(plant.delay), KeyWatch()
    while not plant.done:
        state = plant.observe()
        out.state(state)
        torque = torque_for(node, plant, out, state.seq, timeout, keys)
        t, seq = plant.t, plant.k
        truth, events = plant.apply(line.push(torque))
        out.truth(t, seq, truth, events)
        progress(plant.k)
    return {}


def due_torque(node: Node, plant: PlantSide, out: Outputs, due: int, keys: KeyWatch) -> tuple[Torque | None, int, int]:
    """Realtime: of everything that arrived since the last tick, the newest Torque of seq `due`, its
    arrival time, and how many Torques came too late to be used."""
    chosen, received, late = None, 0, 0
    while (item := node.next(0)) is not None:
        keys.saw(bool(item[3]))
        if not item[3]:  # not from the run's controller: neither applied nor allowed to displace its Torque
            out.events(plant.t, plant.k, plant.gateway.forged(f"a Torque at tick {plant.k}"))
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
    keys.check(node.run)
    return chosen, received, late


def run_realtime(node: Node, plant: PlantSide, out: Outputs, progress: Progress, start: int) -> dict[str, int]:
    """The ticks on the wall clock from `start` (perf_counter ns), or on the drive's own. Returns how
    many Torques arrived too late (`late`) and how many ticks the plant itself started more than
    half a period late (`overrun`: it lost the clock)."""
    period = round(plant.scenario.period * 1e9)
    own_clock = plant.drive.owns_clock
    sent, late, overrun, keys = 0, 0, 0, KeyWatch()
    while not plant.done:
        if not own_clock:
            overrun += wait_until(start + plant.k * period) > period // 2
        plant.sample()
        torque, received, stale = due_torque(node, plant, out, plant.k - 1, keys)
        late += stale
        rtt_us = None if torque is None else (received - sent) / 1e3  # `sent`: State k − 1
        sent = out.state(plant.state(rtt_us))
        t, seq = plant.t, plant.k
        truth, events = plant.apply(torque)
        out.truth(t, seq, truth, events)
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


def serve(node: Node, plant: PlantSide, out: Outputs, progress: Progress, peer_timeout: float, rearm: Rearm) -> None:
    """The run: the drive enabled, the start Event, the ticks, the closing Event."""
    scenario = plant.scenario
    channels = [kind for kind in TICK_KINDS if kind != "truth" or plant.drive.has_truth]
    realtime = scenario.clock.mode == "realtime"
    if realtime:
        sys.setswitchinterval(SWITCH_S)
        tighten_timer_slack()
    try:
        plant.drive.enable()  # in here: a drive that cannot start (a servo off the bus) aborts the run, named
        publish_notes(node, plant)
        start = time.perf_counter_ns() + round(scenario.period * 1e9)  # tick 0, a period from now
        wall = start + time.time_ns() - time.perf_counter_ns()
        node.event(0.0, "start", f"{plant.steps} ticks, {scenario.clock.mode}", 0, wall_ns=wall, channels=channels)
        loop = (run_realtime(node, plant, out, progress, start) if realtime
                else run_lockstep(node, plant, out, progress, peer_timeout))
        plant.drive.stop()  # the controlled stop, before the closing Event: a fault there aborts the run
        publish_notes(node, plant)
    except (PeerError, Stopped, DriveFault, ScenarioError) as err:
        try_to_hold(plant.drive)  # whatever ended the run, the arm is left in the drive's safe state
        rearm.ended = True
        stopped = try_to_stop(plant.drive)
        publish_notes(node, plant)
        out.flush()
        detail = "; ".join(filter(None, [str(err) or "stopped by a signal", stopped]))
        node.event(plant.t, "aborted", detail, plant.k, counts=plant.final_counts(replayed=node.replayed["torque"]))
        leave_after_the_recorder(node)
        raise
    rearm.ended = True
    out.flush()
    node.event(plant.t, "end", f"{plant.k} ticks", plant.k,
               counts=plant.final_counts(**loop, replayed=node.replayed["torque"]))
    leave_after_the_recorder(node)


def main(scenario: Scenario, config: zenoh.Config, run: str, key: bytes, peer_timeout: float = 10.0,
         progress: bool = False) -> None:
    """Serve one run as its plant, with the scenario's drive. `peer_timeout` bounds the wait for the
    controller and the recorder at the start and, in lockstep, for each Torque."""
    nominal = robot_of(scenario)
    drive = Supervised(open_drive(scenario, nominal.dof), scenario.plant.drive)
    plant = PlantSide(scenario, drive, nominal)
    try:
        with open_node("plant", run, scenario.clock.mode, config, key, scenario) as node:
            node.subscribe(node.keys["torque"])
            out = Outputs(node)
            rearm = Rearm(node, plant, out)
            node.answer(rearm_key(run), rearm)
            node.announce()
            node.wait_for(("controller", "recorder"), peer_timeout)
            node.required = frozenset({"controller", "recorder"})
            serve(node, plant, out, Progress(plant.steps, progress), peer_timeout, rearm)
    finally:
        drive.close()


def publish_notes(node: Node, plant: PlantSide) -> None:
    try:
        for note in plant.drive.notes():
            node.event(plant.t, "drive", note, plant.k)
    except DriveFault as err:
        print(f"plant: {err}", file=sys.stderr)


def try_to_stop(drive: Supervised) -> str:
    """The drive's controlled stop after the run ended otherwise; what went wrong in it ("": nothing)."""
    try:
        drive.stop()
    except (DriveFault, ScenarioError) as err:
        return str(err)
    return ""


def try_to_hold(drive: Supervised) -> None:
    try:
        drive.hold()
    except DriveFault as err:
        print(f"plant: {err}", file=sys.stderr)
