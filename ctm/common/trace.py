"""A run as arrays: what the metrics and plots read, whether it came from memory or from a log."""

from __future__ import annotations

from dataclasses import dataclass, field

import msgspec
import numpy as np

from ctm.common.messages import State, Telemetry, Torque, Truth
from ctm.common.scenario import Scenario


@dataclass
class Trace:
    """Per-tick arrays of shape (ticks, joints) (or (ticks,)), aligned on seq.

    `q`, `dq` are the truth when a simulator gave it, else the measured q and no dq."""

    scenario: Scenario
    seq: np.ndarray
    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray | None
    q_d: np.ndarray
    dq_d: np.ndarray
    q_hat: np.ndarray
    dq_hat: np.ndarray
    u: np.ndarray
    u_psi: np.ndarray
    tau: np.ndarray  # commanded
    tau_applied: np.ndarray | None
    tau_d: np.ndarray | None
    rtt_us: np.ndarray  # NaN where not measured
    safe: np.ndarray  # the State said the drive was held in its safe state
    misses: int = 0
    events: list[dict] = field(default_factory=list)
    q_measured: np.ndarray | None = None  # the States' q: what the controller saw (quantised, say)
    applied: np.ndarray | None = None  # the States' applied torque over [t − T, t); NaN where the drive cannot say

    @property
    def ticks(self) -> int:
        return self.seq.size


class TraceBuilder:
    """Collects messages of a run, by type, then aligns them on seq."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.states: dict[int, State] = {}
        self.torques: dict[int, Torque] = {}
        self.telemetry: dict[int, Telemetry] = {}
        self.truths: dict[int, Truth] = {}
        self.events: list[dict] = []

    def add(self, *, state: State | None = None, torque: Torque | None = None,
            telemetry: Telemetry | None = None, truth: Truth | None = None) -> None:
        for message, table in ((state, self.states), (torque, self.torques),
                               (telemetry, self.telemetry), (truth, self.truths)):
            if message is not None:
                table[message.seq] = message

    def _dof(self) -> int:
        from ctm.common.setup import robot_of  # the robot model: only for a run that has no State at all

        return robot_of(self.scenario).dof

    def add_event(self, event: msgspec.Struct) -> None:
        self.events.append(msgspec.to_builtins(event))

    def build(self, allow_empty: bool = False) -> Trace:
        """Ticks that have a State and Telemetry (and a Truth, if there is any truth at all); with
        `allow_empty`, a run that has none is a trace of no ticks (the run ended before its first)."""
        seqs = sorted(set(self.states) & set(self.telemetry))
        if self.truths:
            seqs = [s for s in seqs if s in self.truths]
        if not seqs and not allow_empty:
            raise ValueError("the run holds no tick with both a State and a Telemetry message")
        dof = len(next(iter(self.states.values())).q) if self.states else self._dof()

        def stack(table: dict, attr: str) -> np.ndarray:
            values = np.array([getattr(table[s], attr) for s in seqs], dtype=float)
            return values if seqs else values.reshape(0, dof)

        truth = bool(self.truths)
        rtt = np.array([np.nan if self.states[s].rtt_us is None else self.states[s].rtt_us for s in seqs], dtype=float)
        last_misses = self.states[seqs[-1]].misses if seqs else 0
        return Trace(
            scenario=self.scenario,
            seq=np.array(seqs),
            t=np.array([self.states[s].t for s in seqs], dtype=float),
            q=stack(self.truths, "q") if truth else stack(self.states, "q"),
            dq=stack(self.truths, "dq") if truth else None,
            q_d=stack(self.telemetry, "q_d"),
            dq_d=stack(self.telemetry, "dq_d"),
            q_hat=stack(self.telemetry, "q_hat"),
            dq_hat=stack(self.telemetry, "dq_hat"),
            u=stack(self.telemetry, "u"),
            u_psi=stack(self.telemetry, "u_psi"),
            tau=stack(self.telemetry, "tau"),
            tau_applied=stack(self.truths, "tau_applied") if truth else None,
            tau_d=stack(self.truths, "tau_d") if truth else None,
            rtt_us=rtt,
            safe=np.array([self.states[s].safe for s in seqs], dtype=bool),
            misses=last_misses,
            events=self.events,
            q_measured=stack(self.states, "q"),
            applied=np.array([self.states[s].applied or [np.nan] * len(self.states[s].q) for s in seqs], dtype=float),
        )
