"""The simulated arm: the true rigid-body dynamics plus friction, integrated over each tick with
the torque held (zero-order hold).

The smoothed Coulomb friction f_c·tanh(q̇/ε) makes the equations stiff where a joint is nearly at
rest: on paper-panda6 (ε = 0.01 rad/s) its slope f_c/ε through M⁻¹ gives time constants down to
0.25 ms, and a steady arm sits there. An explicit method has to resolve them; this one solves them
exactly instead. Each step is exponential time differencing (Cox & Matthews' ETDRK4, J. Comput. Phys.
176, 2002) with the friction's linearisation at the step's start, −M⁻¹D, as the linear part: in the
M-orthonormal modes of D x = λ M x (LAPACK's dsygv) it is diagonal, and its φ-functions are
scalar (scipy's hyp1f1). Everything else, the rigid-body dynamics and the friction's departure from
its tangent, is sampled by ABA at four stages. Where a velocity crosses the tanh band within a
step, that departure is large: a step whose error estimate exceeds `TOLERANCE` is halved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.linalg import blas, lapack
from scipy.special import exprel, hyp1f1

from common.robots import Robot

DEFAULT_SUBSTEPS = 1
TOLERANCE = 1e-6  # [rad/s]: estimated velocity error of one step; above it the step is halved
MAX_HALVINGS = 6  # at most 64 steps where one was asked for

# ₁F₁(1; k+1; z) = k!·φ_k(z), k = 1, 2, 3: exact at z = 0 and accurate for every z ≤ 0.
_PHI_B = np.array([[2.0], [3.0], [4.0]])
# Rows: the weights, per step h, of N(y₀), N(a) + N(b) and N(c) in ETDRK4's update and of
# N(a) + N(b) − N(y₀) − N(c) in the error estimate (the update minus the second-order
# e^{−hΛ}y₀ + hφ₁N(y₀) + hφ₂(N(c) − N(y₀))), from the rows ₁F₁(1; k+1; −hΛ). In terms of φ_k:
# (φ₁ − 3φ₂ + 4φ₃), 2(φ₂ − 2φ₃), (4φ₃ − φ₂) and (2φ₂ − 4φ₃).
_WEIGHTS = np.array([[1.0, -3.0, 4.0], [0.0, 2.0, -4.0], [0.0, -1.0, 4.0], [0.0, 2.0, -4.0]]) * [1.0, 0.5, 1.0 / 6.0]


@dataclass(frozen=True)
class Friction:
    """τ_f = −(f_v q̇ + f_c tanh(q̇/ε)): viscous plus smoothed Coulomb friction, per joint."""

    viscous: np.ndarray
    coulomb: np.ndarray
    smoothing: float = 0.01

    def torque(self, dq: np.ndarray) -> np.ndarray:
        return -(self.viscous * dq + self.coulomb * np.tanh(dq / self.smoothing))


class RigidBodyPlant:
    """State (q, q̇) of the true robot, advanced one tick at a time.

    `substeps` is the number of equal steps a tick starts from (`None`: `DEFAULT_SUBSTEPS`); each is
    halved while its error estimate exceeds `TOLERANCE`. The result depends on (q, q̇, τ) alone."""

    def __init__(self, robot: Robot, friction: Friction, q0: np.ndarray, dq0: np.ndarray, period: float,
                 substeps: int | None = None) -> None:
        substeps = DEFAULT_SUBSTEPS if substeps is None else substeps
        if substeps < 1:
            raise ValueError(f"plant.substeps must be at least 1, got {substeps}")
        self.robot = robot
        self.friction = friction
        self.q = np.array(q0, dtype=float)
        self.dq = np.array(dq0, dtype=float)
        self.period = period
        self.substeps = substeps
        n, inv_eps = robot.dof, 1.0 / friction.smoothing
        # What a step reads, bound once (a tick has ~100 small-array operations; lookups add up).
        self._constants = (robot.model, robot.data, n, friction.viscous, friction.coulomb, inv_eps,
                           friction.viscous + friction.coulomb * inv_eps, friction.coulomb * inv_eps,
                           np.zeros((n, n)), np.zeros(2 * n))

    def advance(self, tau: np.ndarray) -> None:
        """Integrate [t, t + T) with the joint torque `tau` (commanded plus external) held."""
        h = self.period / self.substeps
        q, dq = self.q, self.dq
        for _ in range(self.substeps):
            q, dq = self._integrate(q, dq, tau, h, MAX_HALVINGS)
        self.q, self.dq = q, dq

    def _integrate(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, h: float,
                   halvings: int) -> tuple[np.ndarray, np.ndarray]:
        q1, dq1, error = self._step(q, dq, tau, h)
        if error <= TOLERANCE or halvings == 0:
            return q1, dq1
        q, dq = self._integrate(q, dq, tau, 0.5 * h, halvings - 1)
        return self._integrate(q, dq, tau, 0.5 * h, halvings - 1)

    def _step(self, q0: np.ndarray, v0: np.ndarray, tau: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, float]:
        """One ETDRK4 step of h: (q, q̇) at its end and the estimated velocity error."""
        model, data, n, viscous, coulomb, inv_eps, slope_at_rest, coulomb_eps, slope, rates = self._constants
        # The friction's slope D = −∂τ_f/∂q̇ at v0 and the modes X of −M⁻¹D: XᵀMX = I, M⁻¹D = XΛX⁻¹,
        # X⁻¹ = XᵀM. The state y = (q, w), w = X⁻¹q̇ the modal velocity, obeys ẏ = −diag(0, Λ)y + N(y)
        # with N = (q̇, X⁻¹q̈ + Λw); q̇ = v has no linear part, so its weights are those at Λ = 0, RK4's.
        t0 = np.tanh(inv_eps * v0)
        slope.flat[:: n + 1] = slope_at_rest - coulomb_eps * (t0 * t0)
        mass = pin.crba(model, data, q0)  # upper triangle, all dsygv and dsymm read
        lam, modes, info = lapack.dsygv(slope, mass, uplo="U")
        if info:
            raise np.linalg.LinAlgError(f"dsygv failed ({info}): mass matrix not positive definite at q = {q0}")
        inverse = blas.dsymm(1.0, mass, modes).T
        rates[n:] = lam

        def rate(y: np.ndarray, v: np.ndarray) -> np.ndarray:
            """N at y, given v = Xw; the torque is τ + Friction.torque(v)."""
            accel = pin.aba(model, data, y[:n], v, tau - viscous * v - coulomb * np.tanh(inv_eps * v))
            return np.concatenate((v, inverse @ accel)) + rates * y

        z = -h * rates
        half = 0.5 * z
        decay, half_decay, half_gain = np.exp(z), np.exp(half), (0.5 * h) * exprel(half)  # (h/2)·φ₁(z/2)
        w0, w1, w2, we = (h * _WEIGHTS) @ hyp1f1(1.0, _PHI_B, z)
        # Cox & Matthews' stages a, b (both at h/2) and c (at h).
        y0 = np.concatenate((q0, inverse @ v0))
        n0 = rate(y0, v0)
        base = half_decay * y0
        ya = base + half_gain * n0
        na = rate(ya, modes @ ya[n:])
        yb = base + half_gain * na
        nb = rate(yb, modes @ yb[n:])
        yc = half_decay * ya + half_gain * (2.0 * nb - n0)
        nc = rate(yc, modes @ yc[n:])
        nab = na + nb
        y1 = decay * y0 + w0 * n0 + w1 * nab + w2 * nc
        error = np.abs(modes @ (we * (nab - n0 - nc))[n:]).max()
        return y1[:n], modes @ y1[n:], error
