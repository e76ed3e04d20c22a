"""One tick of each side of the loop, as plain objects; and the in-process run that chains them.

`PlantSide` is the simulator behind the gateway contract: it samples, publishes what a plant
publishes, and applies the torque that is due. `ControllerSide` answers one State with one
Torque. The Zenoh services wrap exactly these objects, so a lockstep run over Zenoh and the
in-process run compute the same numbers.
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import msgspec
import numpy as np

from common.messages import Event, State, Telemetry, Torque, Truth
from common.scenario import Scenario, per_joint
from common.setup import (controller_of, disturbance_of, gateway_of, initial_q, plant_of, robot_of, sensors_of)
from common.trace import Trace, TraceBuilder


class PlantSide:
    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.nominal = robot_of(scenario)
        self.plant = plant_of(scenario, self.nominal)
        self.tau_d = disturbance_of(scenario, self.nominal.dof)
        self.encoder, self.tachometer = sensors_of(scenario, self.nominal.dof)
        self.gateway = gateway_of(scenario, self.nominal, initial_q(scenario, self.nominal))
        self.damping = per_joint(scenario.gateway.safe_damping, self.nominal.dof, "gateway.safe_damping")
        self.k = 0
        self.steps = scenario.steps
        self.delay = scenario.delay

    @property
    def done(self) -> bool:
        return self.k >= self.steps

    @property
    def t(self) -> float:
        return self.k * self.scenario.period

    def observe(self, rtt_us: float | None = None) -> State:
        """State k as the sensors report it."""
        dq = None if self.tachometer is None else self.tachometer.read(self.plant.dq).tolist()
        return State(self.k, self.t, self.encoder.read(self.plant.q).tolist(), dq, rtt_us, self.gateway.counts["missed"])

    def safe_torque(self) -> np.ndarray:
        """The simulator's safe state: gravity compensation plus joint damping."""
        return self.nominal.gravity(self.plant.q) - self.damping * self.plant.dq

    def apply(self, torque: Torque | None) -> tuple[Truth, list[tuple[str, str]]]:
        """Integrate tick k with the torque due now (seq k − delay), and report its truth."""
        due = self.k - self.delay
        if due < 0:
            tau, events = self.gateway.held.copy(), []
        else:
            decision = self.gateway.decide(torque, due, self.safe_torque())
            tau, events = decision.tau, decision.events
        truth = Truth(self.k, self.t, self.plant.q.tolist(), self.plant.dq.tolist(),
                      self.tau_d[self.k].tolist(), tau.tolist())
        self.plant.advance(tau + self.tau_d[self.k])
        self.k += 1
        return truth, events


class ControllerSide:
    def __init__(self, scenario: Scenario) -> None:
        self.law = controller_of(scenario)

    def step(self, state: State) -> tuple[Torque, Telemetry]:
        dq = None if state.dq is None else np.asarray(state.dq, dtype=float)
        out = self.law.step(state.t, np.asarray(state.q, dtype=float), dq)
        tau = out.tau.tolist()
        telemetry = Telemetry(state.seq, state.t, out.q_d.tolist(), out.dq_d.tolist(), out.q_hat.tolist(),
                              out.dq_hat.tolist(), out.u.tolist(), out.u_psi.tolist(), tau)
        return Torque(state.seq, tau), telemetry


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


def run_inproc(scenario: Scenario, sink: Sink | None = None) -> Trace:
    """Plant and controller in one process, no transport: the reference for every other run.
    `sink` sees every message as the services would publish it (e.g. to write a log)."""
    plant = PlantSide(scenario)
    controller = ControllerSide(scenario)
    line = DelayLine(scenario.delay)
    trace = TraceBuilder(scenario)
    while not plant.done:
        state = plant.observe()
        torque, telemetry = controller.step(state)
        truth, _ = plant.apply(line.push(torque))
        trace.add(state=state, torque=torque, telemetry=telemetry, truth=truth)
        if sink is not None:
            for kind, message in (("state", state), ("torque", torque), ("telemetry", telemetry), ("truth", truth)):
                sink(kind, message, state.t)
    end = Event(plant.t, "plant", "end", f"{plant.k} ticks", plant.k, dict(plant.gateway.counts))
    trace.add_event(end)
    if sink is not None:
        sink("event", end, end.t)
    return trace.build()
