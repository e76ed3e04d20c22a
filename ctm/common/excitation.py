"""Excitation trajectories for identification: a finite Fourier series per joint (Swevers et al. 1997),
periodic, starting and ending each period at rest, within the joint, velocity and torque limits,
its coefficients chosen so that the base regressor along it is well conditioned.

The criterion is the condition number of the base regressor with its columns normalised (each
parameter's column scaled to unit norm, so that units do not decide it), friction included, on
samples of one period. The coefficients are free within the at-rest constraints (a null-space
basis); each joint's series is scaled to its position and velocity bounds, so the optimiser sees
only shapes; the torque limit (of the nominal model: a payload it does not know needs the margin)
shrinks the amplitudes at the end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy import linalg, optimize

from ctm.common.identification import base_parameters, regressor
from ctm.common.robots import Robot
from ctm.common.trajectory import FourierSeries

MARGIN = 0.05  # [rad] kept from each joint's position limits


@dataclass(frozen=True)
class Design:
    series: FourierSeries
    condition: float
    peak_velocity: np.ndarray  # per joint [rad/s]
    peak_torque: np.ndarray  # per joint, of the nominal model [N·m]


@dataclass(frozen=True)
class Bounds:
    amplitude: np.ndarray  # per joint: the largest |q − q(0)| [rad]
    velocity: np.ndarray  # [rad/s]
    torque: np.ndarray  # [N·m]


def bounds_of(robot: Robot, q0: np.ndarray, amplitude: np.ndarray, velocity_share: float,
              torque_share: float) -> Bounds:
    """The bounds a series must keep: the asked amplitude within the joint's limits around q0, and shares of
    the robot's velocity and torque limits."""
    room = np.minimum(robot.model.upperPositionLimit - q0, q0 - robot.model.lowerPositionLimit) - MARGIN
    if (tight := room <= 0.0).any():
        joint = robot.joint_names[int(np.argmax(tight))]
        raise ValueError(f"{joint} starts within {MARGIN} rad of its position limit: no room to excite it")
    return Bounds(np.minimum(amplitude, room), velocity_share * np.asarray(robot.model.velocityLimit, float),
                  torque_share * robot.torque_limit)


def _basis(weights: np.ndarray) -> np.ndarray:
    """Coefficient vectors c with weights · c = 0."""
    return linalg.null_space(weights[None, :])


class _Problem:
    def __init__(self, robot: Robot, q0: np.ndarray, period: float, harmonics: int, bounds: Bounds,
                 samples: int) -> None:
        self.robot, self.q0, self.period, self.bounds = robot, q0, period, bounds
        l = np.arange(1, harmonics + 1, dtype=float)
        self.sine_basis, self.cosine_basis = _basis(l), _basis(l**2)  # q̇(0) = 0, q̈(0) = 0
        self.t = np.arange(samples) * period / samples
        self.dense = np.linspace(0.0, period, 40 * harmonics * 25 + 1)  # where the bounds are kept: between samples too
        self.columns = base_parameters(robot).independent
        self.free = self.sine_basis.shape[1]

    def series(self, x: np.ndarray) -> FourierSeries:
        """The series of free coefficients x, each joint scaled to its position and velocity bounds."""
        dof = self.robot.dof
        x = x.reshape(dof, 2, self.free)
        sine, cosine = x[:, 0] @ self.sine_basis.T, x[:, 1] @ self.cosine_basis.T
        raw = FourierSeries(self.period, sine, cosine)
        q, dq, _ = raw.table(self.dense)
        scale = np.minimum(self.bounds.amplitude / np.abs(q).max(axis=0), self.bounds.velocity / np.abs(dq).max(axis=0))
        return FourierSeries(self.period, sine * scale[:, None], cosine * scale[:, None])

    def condition(self, series: FourierSeries) -> float:
        q, dq, ddq = series.table(self.t)
        y = regressor(self.robot, self.q0 + q, dq, ddq)[:, self.columns]
        s = np.linalg.svd(y / np.maximum(np.linalg.norm(y, axis=0), 1e-12), compute_uv=False)
        return float(s[0] / max(s[-1], 1e-12))

    def peak_torque(self, series: FourierSeries) -> np.ndarray:
        q, dq, ddq = series.table(self.t)
        model, data = self.robot.model, self.robot.data
        tau = np.array([pin.rnea(model, data, self.q0 + q[i], dq[i], ddq[i]) for i in range(self.t.size)])
        return np.abs(tau).max(axis=0)


def design(robot: Robot, q0: np.ndarray, period: float = 10.0, harmonics: int = 5,
           amplitude: np.ndarray | float = 0.8, velocity_share: float = 0.5, torque_share: float = 0.6,
           seed: int = 0, candidates: int = 16, iterations: int = 20, samples: int = 250) -> Design:
    """A well-conditioned excitation about q0 (best of `candidates` random draws, then refined)."""
    if harmonics < 2:
        raise ValueError(f"harmonics must be at least 2 (a series at rest at its start needs two), got {harmonics}")
    q0 = np.asarray(q0, dtype=float)
    bounds = bounds_of(robot, q0, np.broadcast_to(np.asarray(amplitude, float), q0.shape), velocity_share,
                       torque_share)
    problem = _Problem(robot, q0, period, harmonics, bounds, samples)
    rng = np.random.default_rng(seed)
    size = robot.dof * 2 * problem.free

    def cost(x: np.ndarray) -> float:
        return np.log(problem.condition(problem.series(x)))

    draws = [rng.normal(size=size) for _ in range(candidates)]
    best = min(draws, key=cost)
    refined = optimize.minimize(cost, best, method="L-BFGS-B", options={"maxiter": iterations})
    series = problem.series(refined.x if refined.fun < cost(best) else best)
    for _ in range(20):  # the torque bound: shrink the joints' amplitudes together until it holds
        excess = (problem.peak_torque(series) / bounds.torque).max()
        if excess <= 1.0:
            break
        shrink = 0.95 / excess ** 0.5
        series = FourierSeries(period, series.sine * shrink, series.cosine * shrink)
    q, dq, _ = series.table(problem.dense)
    return Design(series, problem.condition(series), np.abs(dq).max(axis=0), problem.peak_torque(series))
