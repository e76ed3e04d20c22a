"""The simulated arm: the true rigid-body dynamics plus friction, integrated over each tick with
the torque held (zero-order hold).

The smoothed Coulomb friction f_c·tanh(q̇/ε) makes the equations stiff where a joint is nearly at
rest: on paper-panda6 (ε = 0.01 rad/s) its slope f_c/ε through M⁻¹ gives time constants down to
0.25 ms, a steady arm sits there, and every new torque kicks that fast motion. An explicit method
has to resolve it; this one solves it exactly instead. Each step is exponential time differencing
(Cox & Matthews' ETDRK4, J. Comput. Phys. 176, 2002) whose linear part is the friction's
linearisation at the step's start with q̇ = v: in the M-orthonormal modes of D x = λ M x (LAPACK's
dsygv) each mode is a scalar system, solved exactly through φ-functions (scipy's hyp1f1), q included.
Everything else, the rigid-body dynamics and the friction's departure from its tangent, is sampled
by ABA at four stages. Where a velocity crosses the tanh band within a step that departure is
large: a step whose error estimate exceeds `TOLERANCE` is halved.
"""

from __future__ import annotations


import numpy as np
import pinocchio as pin
from scipy.linalg import blas, lapack
from scipy.special import hyp1f1

from ctm.common.friction import Friction
from ctm.common.robots import Robot

DEFAULT_SUBSTEPS = 1
TOLERANCE = 1e-6  # [rad/s]: estimated velocity error of one step; above it the step is halved
MAX_HALVINGS = 6  # at most 64 steps where one was asked for

# Rows of ₁F₁(1; k+1; x) = k!·φ_k(x), exact at x = 0 and accurate for every x ≤ 0 (φ₀ = eˣ): φ₀, φ₁
# at z/2, then φ₀ … φ₄ at z, z = −hλ.
_PHI_K = np.array([[1.0], [2.0], [1.0], [2.0], [3.0], [4.0], [5.0]])
_PHI_AT = np.array([[0.5], [0.5], [1.0], [1.0], [1.0], [1.0], [1.0]])
_FAR = 1e3  # below −_FAR hyp1f1 slows down (5 s at −1e12, which a stiff friction reaches); the recurrence is exact there


def phi_rows(x: np.ndarray) -> np.ndarray:
    """₁F₁(1; k+1; x) = k!·φ_k(x) of the rows of `_PHI_K` at x ≤ 0 (the rows of `x`): scipy's hyp1f1,
    and beyond −_FAR the recurrence (k+1)!·φ_{k+1} = (k!·φ_k − 1)·(k+1)/x from φ₀ = eˣ, where it
    cancels nothing."""
    rows = hyp1f1(1.0, _PHI_K, np.maximum(x, -_FAR))  # NaN stays NaN
    far = x < -_FAR
    if not far.any():
        return rows
    x = np.where(far, x, -1.0)
    recurred = np.exp(x) * np.ones_like(_PHI_K)
    for k in range(1, int(_PHI_K.max())):
        recurred = np.where(_PHI_K > k, (recurred - 1.0) * (k / x), recurred)
    return np.where(far, recurred, rows)
# ETDRK4's coefficients from those rows (the 1/k! folded in), each times h^power. The stages'
# φ₀(z/2) and (h/2)φ₁(z/2); then the weights of w₀, n(y₀), n(a) + n(b), n(c) in the step's r:
# hφ₁, h²(φ₂ − 3φ₃ + 4φ₄), 2h²(φ₃ − 2φ₄), h²(4φ₄ − φ₃); in its w: φ₀, h(φ₁ − 3φ₂ + 4φ₃),
# 2h(φ₂ − 2φ₃), h(4φ₃ − φ₂); and in the error estimate, the w update minus the second-order
# φ₀w₀ + hφ₁n(y₀) + hφ₂(n(c) − n(y₀)): 0, −e, e, −e with e = 2h(φ₂ − 2φ₃).
_ERROR = [0, 0, 0, 0, 1, -2 / 3, 0]  # e from the rows
_COEFFICIENTS = np.array([
    [1, 0, 0, 0, 0, 0, 0], [0, 0.5, 0, 0, 0, 0, 0],
    [0, 0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0.5, -0.5, 1 / 6], [0, 0, 0, 0, 0, 1 / 3, -1 / 6], [0, 0, 0, 0, 0, -1 / 6, 1 / 6],
    [0, 0, 1, 0, 0, 0, 0], [0, 0, 0, 1, -1.5, 2 / 3, 0], [0, 0, 0, 0, 1, -2 / 3, 0], [0, 0, 0, 0, -0.5, 2 / 3, 0],
    [0] * 7, np.negative(_ERROR), _ERROR, np.negative(_ERROR),
])
_POWERS = np.array([[0], [1], [1], [2], [2], [2], [0], [1], [1], [1], [1], [1], [1], [1]])


def _scaled(h: float) -> tuple[np.ndarray, np.ndarray]:
    """The coefficients times h^power, and where the φ rows are taken, per λ (−h/2 or −h)."""
    return _COEFFICIENTS * h ** _POWERS, -h * _PHI_AT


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
        # What a step reads, bound once (a step is some 70 small-array operations; lookups add up).
        self._constants = (robot.model, robot.data, n, friction.viscous, friction.coulomb, inv_eps,
                           friction.viscous + friction.coulomb * inv_eps, friction.coulomb * inv_eps, np.zeros((n, n)))
        self._h = period / substeps
        self._scaled = _scaled(self._h)  # for the steps not halved

    def advance(self, tau: np.ndarray) -> None:
        """Integrate [t, t + T) with the joint torque `tau` (commanded plus external) held."""
        q, dq = self.q, self.dq
        for _ in range(self.substeps):
            q, dq = self._integrate(q, dq, tau, self._h, MAX_HALVINGS)
        self.q, self.dq = q, dq

    def library_calls(self, tau: np.ndarray) -> None:
        """Only the library calls of one tick at the current state, in the integrator's order:
        per substep Pinocchio's CRBA, LAPACK's dsygv, BLAS's dsymm, the φ-functions (scipy's hyp1f1)
        and Pinocchio's ABA four times (no step halved). `ctm bench` times it as the floor under
        the plant's own Python."""
        model, data, *_, slope = self._constants
        scaled, at = self._scaled
        q, v = self.q, self.dq
        for _ in range(self.substeps):
            mass = pin.crba(model, data, q)
            lam, modes, _ = lapack.dsygv(slope, mass, uplo="U")
            blas.dsymm(1.0, mass, modes)
            scaled @ phi_rows(at * lam)
            for _ in range(4):
                pin.aba(model, data, q, v, tau)

    def _integrate(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, h: float,
                   halvings: int) -> tuple[np.ndarray, np.ndarray]:
        q1, dq1, error = self._step(q, dq, tau, h)
        if error <= TOLERANCE or halvings == 0:
            return q1, dq1
        q, dq = self._integrate(q, dq, tau, 0.5 * h, halvings - 1)
        return self._integrate(q, dq, tau, 0.5 * h, halvings - 1)

    def _step(self, q0: np.ndarray, v0: np.ndarray, tau: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, float]:
        """One ETDRK4 step of h: (q, q̇) at its end and the estimated velocity error."""
        model, data, n, viscous, coulomb, inv_eps, slope_at_rest, coulomb_eps, slope = self._constants
        # The friction's slope D = −∂τ_f/∂q̇ at v0 and the modes X: XᵀMX = I, M⁻¹D = XΛX⁻¹, X⁻¹ = XᵀM.
        # In them, q − q0 = Xr and q̇ = Xw with ṙ = w, ẇ = −Λw + n(q, q̇), n = X⁻¹q̈ + Λw: the linear
        # part is scalar per mode, and n is what ABA samples.
        t0 = np.tanh(inv_eps * v0)
        slope.flat[:: n + 1] = slope_at_rest - coulomb_eps * (t0 * t0)
        mass = pin.crba(model, data, q0)  # upper triangle, all dsygv and dsymm read
        lam, modes, info = lapack.dsygv(slope, mass, uplo="U")
        if info:
            raise np.linalg.LinAlgError(f"dsygv failed ({info}): mass matrix not positive definite at q = {q0}")
        inverse = blas.dsymm(1.0, mass, modes).T

        def rate(q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """(q̇, n) at (q, Xw); the torque is τ + Friction.torque(q̇)."""
            v = modes @ w
            accel = pin.aba(model, data, q, v, tau - viscous * v - coulomb * np.tanh(inv_eps * v))
            return v, inverse @ accel + lam * w

        scaled, at = self._scaled if h == self._h else _scaled(h)
        coefficients = scaled @ phi_rows(at * lam)
        half_decay, gain = coefficients[0], coefficients[1]
        # Cox & Matthews' stages a, b (both at h/2) and c (at h); their q by RK4's weights (they only
        # feed ABA), the step's q by the exact ones.
        w0 = inverse @ v0
        n0 = inverse @ pin.aba(model, data, q0, v0, tau - viscous * v0 - coulomb * t0) + lam * w0
        base = half_decay * w0
        wa = base + gain * n0
        va, na = rate(q0 + (0.5 * h) * v0, wa)
        vb, nb = rate(q0 + (0.5 * h) * va, base + gain * na)
        _, nc = rate(q0 + h * vb, half_decay * wa + gain * (2.0 * nb - n0))
        # The step's r, its w and the error estimate's w, each a weighted sum of these, then q − q0, q̇, error.
        terms = np.array((w0, n0, na + nb, nc))
        step = np.einsum("kij,ij->kj", coefficients[2:].reshape(3, 4, -1), terms) @ modes.T
        return q0 + step[0], step[1], np.abs(step[2]).max()
