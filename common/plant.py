"""The simulated arm: the true rigid-body dynamics plus friction, integrated over each tick with
the torque held (zero-order hold), by classical RK4 with a fixed number of sub-steps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.robots import Robot


@dataclass(frozen=True)
class Friction:
    """τ_f = −(f_v q̇ + f_c tanh(q̇/ε)): viscous plus smoothed Coulomb friction, per joint."""

    viscous: np.ndarray
    coulomb: np.ndarray
    smoothing: float = 0.01

    def torque(self, dq: np.ndarray) -> np.ndarray:
        return -(self.viscous * dq + self.coulomb * np.tanh(dq / self.smoothing))

    @property
    def present(self) -> bool:
        return bool(np.any(self.viscous) or np.any(self.coulomb))


class RigidBodyPlant:
    """State (q, q̇) of the true robot, advanced one tick at a time."""

    def __init__(
        self, robot: Robot, friction: Friction, q0: np.ndarray, dq0: np.ndarray, period: float, substeps: int = 4
    ) -> None:
        if substeps < 1:
            raise ValueError(f"plant.substeps must be at least 1, got {substeps}")
        self.robot = robot
        self.friction = friction
        self.q = np.array(q0, dtype=float)
        self.dq = np.array(dq0, dtype=float)
        self.period = period
        self.substeps = substeps
        self.has_friction = friction.present  # skipped on the 1 kHz path when absent

    def _derivative(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.has_friction:
            tau = tau + self.friction.torque(dq)
        return dq, self.robot.forward_dynamics(q, dq, tau)

    def advance(self, tau: np.ndarray) -> None:
        """Integrate [t, t + T) with the joint torque `tau` (commanded plus external) held."""
        h = self.period / self.substeps
        q, dq = self.q, self.dq
        for _ in range(self.substeps):
            k1q, k1v = self._derivative(q, dq, tau)
            k2q, k2v = self._derivative(q + 0.5 * h * k1q, dq + 0.5 * h * k1v, tau)
            k3q, k3v = self._derivative(q + 0.5 * h * k2q, dq + 0.5 * h * k2v, tau)
            k4q, k4v = self._derivative(q + h * k3q, dq + h * k3v, tau)
            q = q + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
            dq = dq + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        self.q, self.dq = q, dq
