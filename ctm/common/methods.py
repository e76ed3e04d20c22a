"""The five ways of getting the velocity (and the robust signal) that the computed-torque law needs.

Every method is a per-joint, linear, discrete-time system with one interface:

    state, q̂, v̂, u_ψ = method.update(state, q_k, q̇_meas_k, ν_prev)

where ν_prev is the acceleration command that was actually applied over the last sample
(the transport delay is the caller's business) and `state` is an array of shape (joints, size).
Being linear and pure, the same code runs the robot and builds the sampled closed loop that the
gain checks analyse.

- CV:  v̂ = measured q̇ (tachometer), eqs. (2), (5), (7).
- FD:  v̂ = first-order low-pass of the backward difference of q (the industrial baseline).
- OB:  Luenberger observer (12) on [q, q̇]; u_ψ = 0.
- PM:  the paper's modified dual loop (15), (16), (18). With d̂ := −u_ψ it is a linear
       extended-state observer on [q, q̇, d] with gains (L_p, L_v, L_ψ), driven by the applied
       command ν = q̈_d − u + u_ψ: then v̂ obeys (16) exactly (ν + d̂ = q̈_d − u) and
       d̂ = L_ψ ∫ (q − q̂), i.e. u_ψ = −L_ψ ∫ (q − q̂) as in (18).
- CDL: conventional dual loop: OB's observer is driven by ν including u_ψ, and
       u_ψ = Ψ(q − q̂) with the stable filter Ψ(s) = −N(s) Q(s), N(s) = s² + (L_p + K_v)s +
       (L_v + K_v L_p), Q(s) = γ / (s³ + L_p s² + L_v s + γ), sampled by Tustin's rule on the
       observer's residual, its DC gain matched to the sampled observer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ctm.common.discretisation import sampled_observer


@dataclass(frozen=True)
class Gains:
    """Per-joint gain vectors of the nominal controller (21), the observer (22) and the robust loop."""

    kp: np.ndarray
    kv: np.ndarray
    lp: np.ndarray
    lv: np.ndarray
    lpsi: np.ndarray
    fd_cutoff: float = 100.0
    cdl_gamma: np.ndarray | None = None

    @classmethod
    def from_bandwidths(cls, wc: np.ndarray, wo: np.ndarray, lpsi: np.ndarray, **extra) -> Gains:
        wc, wo = np.asarray(wc, float), np.asarray(wo, float)
        with np.errstate(over="ignore"):  # ω² of a huge ω: setup.gains_of names the infinite gain
            return cls(kp=wc**2, kv=2 * wc, lp=2 * wo, lv=wo**2, lpsi=np.asarray(lpsi, float), **extra)

    @property
    def dof(self) -> int:
        return self.kp.size


class Estimate(Protocol):
    size: int

    def initial(self, q0: np.ndarray, observer_q0: np.ndarray) -> np.ndarray: ...

    def update(
        self, state: np.ndarray, q: np.ndarray, dq: np.ndarray | None, nu_prev: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...

    def restart(
        self, state: np.ndarray, q: np.ndarray, dq: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Like `update`, but without integrating: the estimate set to the measured position at rest
        (q̂ = q, v̂ = 0), the robust integrator kept as it was. Used while the drive is held."""
        ...


def _apply(matrices: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Per-joint matrix–vector products: (j, n, m) × (j, m) → (j, n)."""
    return np.einsum("jnm,jm->jn", matrices, state)


class MeasuredVelocity:
    """CV: the tachometer's q̇, used as it is."""

    size = 0

    def initial(self, q0: np.ndarray, observer_q0: np.ndarray) -> np.ndarray:
        return np.zeros((q0.size, 0))

    def update(self, state, q, dq, nu_prev):
        if dq is None:
            raise ValueError("method CV needs measured velocities, but the State carries no dq")
        zero = np.zeros_like(q)
        return state, q.copy(), np.asarray(dq, float).copy(), zero

    def restart(self, state, q, dq):
        return self.update(state, q, dq, None)


class FilteredDifference:
    """FD: v̂_k = v̂_{k−1} + α ((q_k − q_{k−1})/T − v̂_{k−1}), α = T / (T + 1/(2π f_c)) as in libfranka."""

    size = 2

    def __init__(self, period: float, cutoff: float) -> None:
        self.period = period
        self.alpha = period / (period + 1.0 / (2.0 * np.pi * cutoff))

    def initial(self, q0, observer_q0):
        return np.stack([np.asarray(q0, float), np.zeros(q0.size)], axis=1)

    def update(self, state, q, dq, nu_prev):
        raw = (q - state[:, 0]) / self.period
        v = state[:, 1] + self.alpha * (raw - state[:, 1])
        return np.stack([q, v], axis=1), q.copy(), v, np.zeros_like(q)

    def restart(self, state, q, dq):
        zero = np.zeros_like(q)
        return np.stack([q, zero], axis=1), q.copy(), zero, zero.copy()


class Observer:
    """OB (two states) and PM (three states: the robust integrator as the extended state d̂ = −u_ψ)."""

    def __init__(self, gains: list[np.ndarray], period: float, discretisation: str = "exact") -> None:
        joints = [sampled_observer([g[j] for g in gains], period, discretisation) for j in range(gains[0].size)]
        self.size = len(gains)
        self.m = np.stack([o.m for o in joints])
        self.n = np.stack([o.n for o in joints])
        self.h = np.stack([o.h for o in joints])
        self.h_nu = np.array([o.h_nu for o in joints])
        self.l = np.stack([o.l for o in joints])
        self.tick = self._one_map()

    def _one_map(self) -> np.ndarray:
        """`correct` for every joint at once as one matrix W: x̂_k = W [x̂_{k−1}; ν_{k−1}; q_k], with
        x̂ flattened joint by joint. Substituting the residual, x̂_k = (M − L H) x̂_{k−1} + (N − L h) ν_{k−1}
        + L q_k per joint: one product on the 1 kHz path instead of a dozen small ones."""
        dof, size = self.m.shape[0], self.size
        w = np.zeros((dof * size, dof * size + 2 * dof))
        for j in range(dof):
            rows = slice(j * size, (j + 1) * size)
            w[rows, rows] = self.m[j] - np.outer(self.l[j], self.h[j])
            w[rows, dof * size + j] = self.n[j] - self.l[j] * self.h_nu[j]
            w[rows, dof * size + dof + j] = self.l[j]
        return w

    def initial(self, q0, observer_q0):
        state = np.zeros((q0.size, self.size))
        state[:, 0] = observer_q0
        return state

    def correct(self, state: np.ndarray, q: np.ndarray, nu_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The new estimate and the residual r_k it was corrected with."""
        residual = q - np.einsum("jn,jn->j", self.h, state) - self.h_nu * nu_prev
        state = _apply(self.m, state) + self.n * nu_prev[:, None] + self.l * residual[:, None]
        return state, residual

    def update(self, state, q, dq, nu_prev):
        stacked = np.concatenate((state.ravel(), nu_prev, q))
        return self.read((self.tick @ stacked).reshape(state.shape))

    def restart(self, state, q, dq):
        state = state.copy()
        state[:, 0], state[:, 1] = q, 0.0
        return self.read(state)

    def read(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(state, q̂, v̂, u_ψ); q̂ and v̂ are views of a state that is never changed in place."""
        u_psi = -state[:, 2] if self.size == 3 else np.zeros(state.shape[0])
        return state, state[:, 0], state[:, 1], u_psi


def cdl_filter(lp: float, lv: float, kv: float, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator of Ψ(s) = −N(s) γ / (s³ + L_p s² + L_v s + γ)."""
    numerator = -gamma * np.array([1.0, lp + kv, lv + kv * lp])
    denominator = np.array([1.0, lp, lv, gamma])
    return numerator, denominator


class ConventionalDualLoop:
    """CDL: OB's observer driven by ν including u_ψ, and u_ψ = Ψ(residual) with a stable Ψ.

    CDL has no integrator: it removes a constant disturbance only because Ψ(0) = −N(0) cancels
    the observer's steady-state residual exactly. Sampling shifts that residual by O(T), so the
    sampled Ψ is rescaled to the DC gain that the sampled observer needs (`dc_gain`)."""

    def __init__(self, gains: Gains, period: float, discretisation: str = "exact") -> None:
        from scipy import signal  # CDL only: the other methods' services need not load it

        self.observer = Observer([gains.lp, gains.lv], period, discretisation)
        gamma = gains.lpsi if gains.cdl_gamma is None else gains.cdl_gamma
        filters = []
        for j in range(gains.dof):
            num, den = cdl_filter(gains.lp[j], gains.lv[j], gains.kv[j], gamma[j])
            a, b, c, d, _ = signal.cont2discrete(signal.tf2ss(num, den), period, method="bilinear")
            dc = (c @ np.linalg.solve(np.eye(a.shape[0]) - a, b) + d).item()
            scale = self.dc_gain(j, gains.kv[j]) / dc
            filters.append((a, b[:, 0], scale * c[0], scale * d[0, 0]))
        self.fa = np.stack([f[0] for f in filters])
        self.fb = np.stack([f[1] for f in filters])
        self.fc = np.stack([f[2] for f in filters])
        self.fd = np.array([f[3] for f in filters])
        self.size = 2 + self.fa.shape[1]

    def dc_gain(self, j: int, kv: float) -> float:
        """Ψ(1) for which q = 0 is the equilibrium under a constant disturbance: with ν = 1 held,
        solve the observer's fixed point x̂ = M x̂ + N + L r, r = −H x̂ − h, then ν = −K_v v̂ + Ψ(1) r."""
        o = self.observer
        system = np.zeros((3, 3))
        system[:2, :2] = np.eye(2) - o.m[j]
        system[:2, 2] = -o.l[j]
        system[2, :2] = o.h[j]
        system[2, 2] = 1.0
        v_hat, r = np.linalg.solve(system, np.array([o.n[j][0], o.n[j][1], -o.h_nu[j]]))[1:]
        return (1.0 + kv * v_hat) / r

    def initial(self, q0, observer_q0):
        state = np.zeros((q0.size, self.size))
        state[:, 0] = observer_q0
        return state

    def update(self, state, q, dq, nu_prev):
        observed, residual = self.observer.correct(state[:, :2], q, nu_prev)
        xi = state[:, 2:]
        u_psi = np.einsum("jn,jn->j", self.fc, xi) + self.fd * residual
        xi = _apply(self.fa, xi) + self.fb * residual[:, None]
        return np.concatenate([observed, xi], axis=1), observed[:, 0].copy(), observed[:, 1].copy(), u_psi

    def restart(self, state, q, dq):
        """The observer at the measured position, at rest, and Ψ's filter emptied: u_ψ = 0."""
        state = np.zeros_like(state)
        state[:, 0] = q
        zero = np.zeros_like(q)
        return state, q.copy(), zero, zero.copy()


def make_estimate(method: str, gains: Gains, period: float, discretisation: str = "exact") -> Estimate:
    """The velocity source of a method name."""
    if method == "CV":
        return MeasuredVelocity()
    if method == "FD":
        return FilteredDifference(period, gains.fd_cutoff)
    if method == "OB":
        return Observer([gains.lp, gains.lv], period, discretisation)
    if method == "PM":
        return Observer([gains.lp, gains.lv, gains.lpsi], period, discretisation)
    if method == "CDL":
        return ConventionalDualLoop(gains, period, discretisation)
    raise ValueError(f"unknown method {method!r}: use one of CV, FD, OB, CDL, PM")
