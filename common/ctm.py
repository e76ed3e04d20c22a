"""The computed-torque controller: reference, velocity source and the law (9), (10), (15).

    e = q_d − q,  ê = q̇_d − v̂,  u = −K_p e − K_v ê,  ν = q̈_d − u + u_ψ,
    τ = M(q) ν + V(q, v̂) + G(q)

It keeps the commands it sent in a delay line so that the observer is driven by the command that
was actually applied over the last sample: ν_{k−1} with no transport delay, ν_{k−2} with one.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from common.methods import Estimate, Gains
from common.robots import Robot
from common.trajectory import Reference


@dataclass(frozen=True)
class Output:
    tau: np.ndarray
    q_d: np.ndarray
    dq_d: np.ndarray
    q_hat: np.ndarray
    dq_hat: np.ndarray
    u: np.ndarray
    u_psi: np.ndarray


def command(gains: Gains, q: np.ndarray, v_hat: np.ndarray, u_psi: np.ndarray,
            q_d: np.ndarray, dq_d: np.ndarray, ddq_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, ν): the outer-loop input (10) and the acceleration command that goes into the torque."""
    u = -gains.kp * (q_d - q) - gains.kv * (dq_d - v_hat)
    return u, ddq_d - u + u_psi


class ComputedTorque:
    def __init__(self, robot: Robot, reference: Reference, estimate: Estimate, gains: Gains,
                 delay: int, q0: np.ndarray, observer_q0: np.ndarray) -> None:
        self.robot = robot
        self.reference = reference
        self.estimate = estimate
        self.gains = gains
        self.state = estimate.initial(np.asarray(q0, float), np.asarray(observer_q0, float))
        # Before tick 0 the plant holds gravity compensation: ν = 0 in the nominal model.
        self.sent = deque([np.zeros(robot.dof) for _ in range(delay + 1)], maxlen=delay + 1)

    def step(self, t: float, q: np.ndarray, dq: np.ndarray | None) -> Output:
        q = np.asarray(q, dtype=float)
        self.state, q_hat, v_hat, u_psi = self.estimate.update(self.state, q, dq, self.sent[0])
        q_d, dq_d, ddq_d = self.reference.sample(t)
        u, nu = command(self.gains, q, v_hat, u_psi, q_d, dq_d, ddq_d)
        self.sent.append(nu)
        tau = self.robot.mass(q) @ nu + self.robot.nonlinear(q, v_hat)
        return Output(tau, q_d, dq_d, q_hat, v_hat, u, u_psi)
