"""Gain checks: the continuous conditions of the paper and the sampled closed loop at 1 kHz.

Continuous (Section IV-B): A_F = [[0, 1], [−K_p, −K_v]] and the observer matrix A_L (20) must be
Hurwitz; for PM the Routh bound is L_ψ < L_p L_v (= 2ω_o³ with (22)).

Sampled: per joint, the nominal plant after computed torque is q̈ = β ν (β = 1 when the model is
exact; β ≠ 1 stands for inertia error, M⁻¹M̂). One tick of plant, method and delay line is a
linear map of z = [q, q̇, method state, ν_{k−1} … ν_{k−1−D}]; its matrix is built by applying the
very code that runs the robot to the unit vectors, and the loop is stable iff its spectral radius
is below one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ctm.common.ctm import command
from ctm.common.discretisation import integrator_chain
from ctm.common.methods import Estimate, Gains, cdl_filter


def controller_matrix(kp: float, kv: float) -> np.ndarray:
    return np.array([[0.0, 1.0], [-kp, -kv]])


def observer_matrix(gains: list[float]) -> np.ndarray:
    """A_L of (20): first column −gains, ones on the superdiagonal."""
    a = np.eye(len(gains), k=1)
    a[:, 0] = -np.asarray(gains, dtype=float)
    return a


def eigenvalues(matrix: np.ndarray) -> np.ndarray:
    """The eigenvalues; +inf for a matrix that overflowed (gains beyond anything the loop can use)."""
    return np.linalg.eigvals(matrix) if np.all(np.isfinite(matrix)) else np.array([np.inf])


def continuous_poles(method: str, gains: Gains, j: int) -> dict[str, np.ndarray]:
    """The eigenvalues that the continuous design of joint j must have in the open left half-plane."""
    poles = {"A_F": eigenvalues(controller_matrix(gains.kp[j], gains.kv[j]))}
    if method in ("OB", "CDL"):
        poles["A_L"] = eigenvalues(observer_matrix([gains.lp[j], gains.lv[j]]))
    if method == "PM":
        poles["A_L"] = eigenvalues(observer_matrix([gains.lp[j], gains.lv[j], gains.lpsi[j]]))
    if method == "CDL":
        gamma = gains.lpsi if gains.cdl_gamma is None else gains.cdl_gamma
        denominator = cdl_filter(gains.lp[j], gains.lv[j], gains.kv[j], gamma[j])[1]
        poles["Psi"] = np.roots(denominator) if np.all(np.isfinite(denominator)) else np.array([np.inf])
    return poles


def transition_matrices(estimate: Estimate, gains: Gains, period: float, delay: int,
                        input_scale: float = 1.0) -> np.ndarray:
    """Per-joint one-tick transition matrices of the sampled loop, shape (joints, m, m)."""
    a, b = integrator_chain(2, period)
    b = input_scale * b[:, 0]
    dof, size = gains.dof, estimate.size
    m = 2 + size + delay + 1
    zeros = np.zeros(dof)

    def tick(z: np.ndarray) -> np.ndarray:
        plant, state, sent = z[:, :2], z[:, 2:2 + size], z[:, 2 + size:]
        q, dq = plant[:, 0], plant[:, 1]
        state, _, v_hat, u_psi = estimate.update(state, q, dq, sent[:, -1])
        _, nu = command(gains, q, v_hat, u_psi, zeros, zeros, zeros)
        sent = np.concatenate([nu[:, None], sent[:, :-1]], axis=1)  # newest first
        applied = sent[:, delay]
        plant = plant @ a.T + applied[:, None] * b[None, :]
        return np.concatenate([plant, state, sent], axis=1)

    columns = [tick(np.repeat(np.eye(m)[i][None, :], dof, axis=0)) for i in range(m)]
    return np.stack(columns, axis=2)


@dataclass(frozen=True)
class StabilityReport:
    method: str
    continuous_stable: bool
    discrete_stable: bool
    routh_bound: list[float]  # L_p L_v per joint (PM needs L_ψ below it)
    spectral_radius: list[float]  # per joint
    continuous_poles: list[dict[str, list[complex]]]
    rate: float
    delay: int

    def failures(self) -> list[str]:
        """One line per failing joint and figure."""
        lines = []
        for j, poles in enumerate(self.continuous_poles):
            for name, values in poles.items():
                worst = max(p.real for p in values)
                if worst >= 0.0:
                    lines.append(f"joint {j + 1}: {name} has an eigenvalue with real part {worst:.4g} ≥ 0")
        for j, rho in enumerate(self.spectral_radius):
            if rho >= 1.0:
                radius = f"{rho:.6f}" if rho < 1e6 else f"{rho:.3g}"  # 1.000001 against 1, or 5e+233
                lines.append(f"joint {j + 1}: sampled closed loop at {self.rate:g} Hz, delay {self.delay}, "
                             f"has spectral radius {radius} ≥ 1")
        return lines

    @property
    def stable(self) -> bool:
        return self.continuous_stable and self.discrete_stable


def spectral_radius(matrix: np.ndarray) -> float:
    return float(np.max(np.abs(eigenvalues(matrix))))


def check(method: str, estimate: Estimate, gains: Gains, period: float, delay: int,
          input_scale: float = 1.0) -> StabilityReport:
    poles = [continuous_poles(method, gains, j) for j in range(gains.dof)]
    phi = transition_matrices(estimate, gains, period, delay, input_scale)
    radius = [spectral_radius(p) for p in phi]
    return StabilityReport(
        method=method,
        continuous_stable=all(max(p.real for p in values) < 0 for joint in poles for values in joint.values()),
        discrete_stable=all(r < 1.0 for r in radius),
        routh_bound=[float(x) for x in gains.lp * gains.lv],
        spectral_radius=radius,
        continuous_poles=[{k: [complex(x) for x in v] for k, v in joint.items()} for joint in poles],
        rate=1.0 / period,
        delay=delay,
    )
