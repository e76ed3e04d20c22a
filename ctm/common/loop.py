"""One tick of each side of the loop, as plain objects; and the in-process run that chains them.

`PlantSide` is the gateway around one drive: it samples the drive, says in each State what the
drive applied over the last tick and whether it is held, and passes the torque that is due
through the Gateway state machine to the drive (or holds it in its safe state). `ControllerSide`
answers one State with one Torque. The Zenoh services wrap exactly these objects, so a lockstep
run over Zenoh and the in-process run (`run_loop`) compute the same numbers.
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import msgspec
import numpy as np

from ctm.common.ctm import Applied
from ctm.common.drive import Drive, GroundTruth, Reading
from ctm.common.gateway import Decision
from ctm.common.messages import Counts, Event, State, Telemetry, Torque, Truth
from ctm.common.robots import Robot
from ctm.common.scenario import Scenario
from ctm.common.setup import controller_of, gateway_of, robot_of
from ctm.common.trace import Trace, TraceBuilder


class PlantSide:
    def __init__(self, scenario: Scenario, drive: Drive, nominal: Robot | None = None) -> None:
        self.scenario = scenario
        self.drive = drive
        self.nominal = nominal or robot_of(scenario)  # for gravity compensation before the first Torque
        self.gateway = None  # made at the first State: it holds gravity compensation at the first q
        self.k = 0
        self.steps = scenario.steps
        self.delay = scenario.delay
        self.reading: Reading | None = None
        self.truth: GroundTruth | None = None
        # The decisions in effect over the coming ticks: a drive with latency L applies each L ticks late.
        self.effect: deque[Decision] = deque()

    @property
    def done(self) -> bool:
        return self.k >= self.steps

    @property
    def t(self) -> float:
        return self.k * self.scenario.period

    def sample(self) -> None:
        """Read the drive at tick k (and the truth, from a simulator)."""
        self.reading = self.drive.read()
        if self.gateway is None:
            self.gateway = gateway_of(self.scenario, self.nominal, self.reading.q, self.drive.torque_limit)
            self.effect.extend([self.gateway.initial()] * (self.drive.latency + 1))
        if self.drive.has_truth:
            self.truth = self.drive.ground_truth()

    def state(self, rtt_us: float | None = None) -> State:
        """State k: the reading of `sample`, and what the drive applied over the last tick."""
        applied, reading = self.effect[0], self.reading
        tau, how = applied.tau, applied.applied_as
        if reading.applied is not None and tau is not None:  # the drive measured another torque: that one applied
            tau, how = reading.applied, "clamped"
        return State(seq=self.k, t=self.t, q=reading.q.tolist(), safe=self.gateway.safe,
                     applied=[] if tau is None else tau.tolist(), applied_seq=applied.seq,
                     applied_as=how, misses=self.gateway.counts["missed"],
                     dq=None if reading.dq is None else reading.dq.tolist(), rtt_us=rtt_us)

    def observe(self) -> State:
        self.sample()
        return self.state()

    def apply(self, torque: Torque | None) -> tuple[Truth | None, list[tuple[str, str]]]:
        """Drive tick k with the torque due now (seq k − delay), and report its truth."""
        due = self.k - self.delay
        decision = self.gateway.initial() if due < 0 else self.gateway.decide(torque, due)
        if decision.safe:
            decision.tau = self.drive.hold()
            self.gateway.holding(decision.tau)
        else:
            self.drive.write(decision.tau)
        self.effect.append(decision)
        self.effect.popleft()
        truth = None
        if self.truth is not None:
            in_effect = self.effect[0].tau
            truth = Truth(seq=self.k, t=self.t, q=self.truth.q.tolist(), dq=self.truth.dq.tolist(),
                          tau_d=self.truth.tau_d.tolist(),
                          tau_applied=[] if in_effect is None else in_effect.tolist())
        self.k += 1
        return truth, decision.events

    def final_counts(self, **extra: int) -> Counts:
        """What the gateway counted, for the plant's `end` or `aborted` Event."""
        return Counts(**({} if self.gateway is None else self.gateway.counts), **extra)


def applied_of(state: State) -> Applied:
    return Applied(state.applied, state.applied_seq, state.applied_as, state.safe)


class ControllerSide:
    def __init__(self, scenario: Scenario) -> None:
        self.law = controller_of(scenario)

    def step(self, state: State) -> tuple[Torque, Telemetry]:
        dq = None if state.dq is None else np.asarray(state.dq, dtype=float)
        out = self.law.step(state.seq, state.t, np.asarray(state.q, dtype=float), dq, applied_of(state))
        tau = out.tau.tolist()
        telemetry = Telemetry(seq=state.seq, t=state.t, q_d=out.q_d.tolist(), dq_d=out.dq_d.tolist(),
                              q_hat=out.q_hat.tolist(), dq_hat=out.dq_hat.tolist(), u=out.u.tolist(),
                              u_psi=out.u_psi.tolist(), tau=tau)
        return Torque(seq=state.seq, t=state.t, tau=tau), telemetry


class DelayLine:
    """Torques in order of seq, released `delay` ticks after they were sent."""

    def __init__(self, delay: int) -> None:
        self.delay = delay
        self.queue: deque[Torque] = deque()

    def push(self, torque: Torque | None) -> Torque | None:
        if torque is not None:
            self.queue.append(torque)
        return self.queue.popleft() if len(self.queue) > self.delay else None


Sink = Callable[[str, msgspec.Struct, float], None]  # (kind, message, simulated time)


def run_loop(scenario: Scenario, drive: Drive, sink: Sink | None = None) -> Trace:
    """Plant and controller chained in one process, no transport: the reference for every other
    run (`ctm.apps.inproc`). `drive` must be able to step (a simulator); `sink` sees every message as
    the services would publish it (e.g. to write a log)."""
    plant = PlantSide(scenario, drive)
    controller = ControllerSide(scenario)
    line = DelayLine(scenario.delay)
    trace = TraceBuilder(scenario)
    drive.enable()
    try:
        while not plant.done:
            state = plant.observe()
            torque, telemetry = controller.step(state)
            truth, _ = plant.apply(line.push(torque))
            trace.add(state=state, torque=torque, telemetry=telemetry, truth=truth)
            if sink is not None:
                for kind, message in (("state", state), ("torque", torque), ("telemetry", telemetry), ("truth", truth)):
                    if message is not None:
                        sink(kind, message, state.t)
    finally:
        drive.close()
    end = Event(t=plant.t, source="plant", kind="end", detail=f"{plant.k} ticks", seq=plant.k,
                counts=plant.final_counts())
    trace.add_event(end)
    if sink is not None:
        sink("event", end, end.t)
    return trace.build()
