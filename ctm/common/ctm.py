"""The computed-torque controller: reference, velocity source and the law (9), (10), (15).

    e = q_d − q,  ê = q̇_d − v̂,  u = −K_p e − K_v ê,  ν = q̈_d − u + u_ψ,
    τ = M(q) ν + V(q, v̂) + G(q)  (+ F_v v̂ + F_c tanh(v̂/ε) on a model that knows the friction)

Its observer is driven by what the drive applied over the last sample, as the plant reports it
in each State (`Applied`), not by what the controller sent: a torque the gateway clamped is
mapped back to the acceleration command it amounts to, and a torque held after a deadline miss is
the earlier command it repeats. While the drive is held in its safe state the controller does not
integrate: each State restarts the estimates from the measured position (q̂ = q, v̂ = 0, the
robust integrator frozen), so that on re-arm it goes on from there, bumpless.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ctm.common.friction import Friction
from ctm.common.methods import Estimate, Gains
from ctm.common.robots import Robot
from ctm.common.trajectory import Reference

KEPT = 16  # commands remembered by seq: enough for any delay a State can report


@dataclass(frozen=True)
class Output:
    tau: np.ndarray
    q_d: np.ndarray
    dq_d: np.ndarray
    q_hat: np.ndarray
    dq_hat: np.ndarray
    u: np.ndarray
    u_psi: np.ndarray


class Applied(NamedTuple):
    """What a State says the drive did over the last tick (see messages.State)."""

    tau: list[float]  # empty: the drive cannot say
    seq: int  # the Torque it came from, −1: none
    how: str  # State.applied_as
    safe: bool  # the gateway holds the drive in its safe state now


class Sent(NamedTuple):
    """A command as sent, with the state it was computed at (to map a clamped torque back to ν)."""

    nu: np.ndarray
    tau: list[float]
    q: np.ndarray
    v_hat: np.ndarray


def command(gains: Gains, q: np.ndarray, v_hat: np.ndarray, u_psi: np.ndarray,
            q_d: np.ndarray, dq_d: np.ndarray, ddq_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, ν): the outer-loop input (10) and the acceleration command that goes into the torque."""
    u = -gains.kp * (q_d - q) - gains.kv * (dq_d - v_hat)
    return u, ddq_d - u + u_psi


class ComputedTorque:
    def __init__(self, robot: Robot, reference: Reference, estimate: Estimate, gains: Gains,
                 q0: np.ndarray, observer_q0: np.ndarray, ticks: int, period: float,
                 friction: Friction | None = None) -> None:
        self.robot = robot
        self.friction = friction  # compensated, at the estimated velocity
        self.reference = reference
        self.estimate = estimate
        self.gains = gains
        self.state = estimate.initial(np.asarray(q0, float), np.asarray(observer_q0, float))
        self.sent: dict[int, Sent] = {}
        self.zero = np.zeros(robot.dof)
        # The run's reference at its ticks t_k = k·T, sampled once: a look-up on the 1 kHz path.
        self.period = period
        self.table = reference.table(np.arange(ticks) * period)

    def reference_at(self, seq: int, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if 0 <= seq < len(self.table[0]) and t == seq * self.period:
            return self.table[0][seq], self.table[1][seq], self.table[2][seq]
        return self.reference.sample(t)

    def applied_command(self, applied: Applied, q: np.ndarray) -> np.ndarray:
        """The acceleration command ν that the applied torque amounts to in the nominal model."""
        if applied.how == "initial" or not applied.tau:
            return self.zero  # gravity compensation held before the first Torque, or a brake: ν = 0
        sent = self.sent.get(applied.seq)
        if sent is not None and sent.tau == applied.tau:
            return sent.nu
        # Clamped (in the terms it was computed with), or the safe state's (of the position now, at rest).
        at, v_hat = (q, self.zero) if sent is None else (sent.q, sent.v_hat)
        tau = np.asarray(applied.tau, dtype=float)
        return np.linalg.solve(self.robot.mass(at), tau - self.robot.nonlinear(at, v_hat) - self.compensation(v_hat))

    def compensation(self, v_hat: np.ndarray) -> np.ndarray:
        return self.zero if self.friction is None else -self.friction.torque(v_hat)

    def step(self, seq: int, t: float, q: np.ndarray, dq: np.ndarray | None, applied: Applied) -> Output:
        if applied.safe:
            self.state, q_hat, v_hat, u_psi = self.estimate.restart(self.state, q, dq)
        else:
            nu_prev = self.applied_command(applied, q)
            self.state, q_hat, v_hat, u_psi = self.estimate.update(self.state, q, dq, nu_prev)
        q_d, dq_d, ddq_d = self.reference_at(seq, t)
        u, nu = command(self.gains, q, v_hat, u_psi, q_d, dq_d, ddq_d)
        tau = self.robot.inverse_dynamics(q, v_hat, nu)  # M(q) ν + V(q, v̂) + G(q), by RNEA
        if self.friction is not None:
            tau = tau + self.compensation(v_hat)
        self.sent[seq] = Sent(nu, tau.tolist(), q, v_hat)
        self.sent.pop(seq - KEPT, None)
        return Output(tau, q_d, dq_d, q_hat, v_hat, u, u_psi)
