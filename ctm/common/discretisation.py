"""Exact sampling of the per-joint nominal plant and the observer gains placed on it.

After computed-torque linearisation each joint is a chain of integrators driven by the commanded
acceleration ν. Its zero-order-hold model with the extended state [q, q̇, d] (d a constant
acceleration disturbance) is A = [[1, T, T²/2], [0, 1, T], [0, 0, 1]], B = [T²/2, T, 0]ᵀ; the
two-state model is its upper-left block. The observers run in current-estimator form, so that the estimate at tick k already uses q_k:

    x̄_k = A x̂_{k−1} + B ν_{k−1},   x̂_k = x̄_k + L (q_k − C x̄_k),

whose error dynamics are A − L C A. "exact" places their poles at z = exp(s T) for the roots s
of the continuous characteristic polynomial the paper's gains give (s² + L_p s + L_v, or
s³ + L_p s² + L_v s + L_ψ); "euler" is forward Euler of the continuous observer, kept to show
where it goes unstable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def integrator_chain(order: int, period: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH model (A, B) of `order` states [q, q̇(, d)] driven by acceleration.

    The chain's matrix is nilpotent, so its exponential is a finite sum: with the input as one
    more (constant) state, exp([[A_c, B_c], [0, 0]] T) = I + X T + X² T²/2 + X³ T³/6 exactly."""
    block = np.eye(order + 1, k=1)  # q̇ = v, v̇ = ν + d (or ν), ḋ = 0: the input enters the velocity
    if order == 3:
        block[1, 2], block[1, 3], block[2, 3] = 1.0, 1.0, 0.0
    phi, term = np.eye(order + 1), np.eye(order + 1)
    for power in range(1, order + 1):
        term = term @ block * (period / power)
        phi = phi + term
    return phi[:order, :order], phi[:order, order:]


def acker(a: np.ndarray, b: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """Ackermann's formula for a single-input pair: K with eig(A − B K) = `poles`,
    K = [0 … 0 1] [B, AB, …, Aⁿ⁻¹B]⁻¹ p(A). What python-control's `acker` computes (the tests check
    them against each other); written out so that a service need not load python-control and
    SciPy's signal processing, a hundred megabytes, for one 3 × 3 solve."""
    n = a.shape[0]
    reachability = np.hstack([np.linalg.matrix_power(a, k) @ b for k in range(n)])
    coefficients = np.real(np.poly(poles))
    p_of_a = sum(c * np.linalg.matrix_power(a, n - k) for k, c in enumerate(coefficients))
    return np.linalg.solve(reachability.T, np.eye(n)[-1])[None, :] @ p_of_a


@dataclass(frozen=True)
class SampledObserver:
    """One joint's observer as  r_k = q_k − (H x̂_{k−1} + h ν_{k−1}),  x̂_k = M x̂_{k−1} + N ν_{k−1} + L r_k.

    Exact: M, N = A, B and H, h = C A, C B, so r_k is the innovation q_k − C x̄_k.
    Euler: M, N = I + T A_c, T B_c and H, h = C, 0, so r_k = q_k − q̂_{k−1}."""

    m: np.ndarray
    n: np.ndarray
    h: np.ndarray
    h_nu: float
    l: np.ndarray

    @property
    def error_dynamics(self) -> np.ndarray:
        """x̂_k = (M − L H) x̂_{k−1} + … : the matrix whose eigenvalues are the observer's poles."""
        return self.m - np.outer(self.l, self.h)


def sampled_observer(gains: list[float], period: float, method: str = "exact") -> SampledObserver:
    """The observer with continuous gains [L_p, L_v(, L_ψ)] at sample period T."""
    order = len(gains)
    a, b = integrator_chain(order, period)
    c = np.zeros((1, order))
    c[0, 0] = 1.0
    if method == "euler":
        a_c = np.eye(order, k=1)
        b_c = np.zeros(order)
        b_c[1] = 1.0
        l = period * np.asarray(gains, dtype=float)
        return SampledObserver(np.eye(order) + period * a_c, period * b_c, c[0], 0.0, l)
    if method != "exact":
        raise ValueError(f"unknown discretisation {method!r}: use 'exact' or 'euler'")
    z_poles = np.exp(np.roots(np.concatenate([[1.0], gains])) * period)
    # Poles of A − L C A: dual placement on the pair (Aᵀ, (C A)ᵀ).
    l = acker(a.T, (c @ a).T, z_poles).reshape(order)
    return SampledObserver(a, b[:, 0], (c @ a)[0], float((c @ b)[0, 0]), l)
