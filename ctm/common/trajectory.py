"""Reference trajectories q_d(t) with their first two derivatives, from rest to rest (or, for an
identification run, periodic about the start, leaving it at rest)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Reference:
    """q_d(t) from `start` to `target`: a quintic of `duration` seconds (zero velocity and
    acceleration at both ends), the critically damped exponential
    target + (start − target)(1 + λt + λ²t²/2) e^(−λt) with λ = 1/time_constant per joint
    (zero velocity and acceleration at t = 0), a constant hold, or the periodic excitation of an
    identification run: start + a finite Fourier series (`FourierSeries`)."""

    kind: str
    start: np.ndarray
    target: np.ndarray
    duration: float = 2.0
    time_constant: np.ndarray | None = None
    fourier: FourierSeries | None = None

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, q̇_d, q̈_d) at time t."""
        q_d, dq_d, ddq_d = self.table(np.array([t], dtype=float))
        return q_d[0], dq_d[0], ddq_d[0]

    def table(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, q̇_d, q̈_d) at every time of `t`, each of shape (len(t), joints)."""
        t = np.asarray(t, dtype=float)[:, None]
        delta = self.target - self.start
        if self.kind == "hold":
            zero = np.zeros((t.shape[0], self.start.size))
            return self.start + zero, zero, zero.copy()
        if self.kind == "quintic":
            s, ds, dds = _quintic(np.clip(t / self.duration, 0.0, 1.0))
            moving = t < self.duration
            return self.start + delta * s, delta * ds * moving / self.duration, delta * dds * moving / (self.duration * self.duration)
        if self.kind == "exponential":
            lam = 1.0 / self.time_constant
            x = lam * t
            decay = np.exp(-x)
            # s(t) = 1 − (1 + x + x²/2) e^(−x);  ṡ = λ x²/2 e^(−x);  s̈ = λ² (x − x²/2) e^(−x)
            s = 1.0 - (1.0 + x + 0.5 * x**2) * decay
            ds = lam * 0.5 * x**2 * decay
            dds = lam**2 * (x - 0.5 * x**2) * decay
            return self.start + delta * s, delta * ds, delta * dds
        if self.kind == "fourier":
            q, dq, ddq = self.fourier.table(t[:, 0])
            return self.start + q, dq, ddq
        raise ValueError(f"unknown trajectory kind {self.kind!r}")


def _quintic(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """10s³ − 15s⁴ + 6s⁵ and its derivatives in s."""
    return (
        10 * s**3 - 15 * s**4 + 6 * s**5,
        30 * s**2 - 60 * s**3 + 30 * s**4,
        60 * s - 180 * s**2 + 120 * s**3,
    )


@dataclass(frozen=True)
class FourierSeries:
    """Per joint j, q_j(t) − q_j(0) = Σ_l s_jl sin(lωt) + c_jl (cos(lωt) − 1), l = 1..H, ω = 2π/period:
    periodic, and at rest at t = 0 (and at every period's start) when Σ_l l s_jl = 0 and
    Σ_l l² c_jl = 0 (`at_rest`). `sine` and `cosine` have shape (joints, H) [rad]."""

    period: float
    sine: np.ndarray
    cosine: np.ndarray

    @property
    def harmonics(self) -> np.ndarray:
        return np.arange(1, self.sine.shape[1] + 1, dtype=float)

    def table(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q − q(0), q̇, q̈) at every time of `t`, each of shape (len(t), joints)."""
        w = 2.0 * np.pi / self.period * self.harmonics  # (H,)
        phase = np.asarray(t, dtype=float)[:, None] * w  # (T, H)
        sin, cos = np.sin(phase), np.cos(phase)
        q = sin @ self.sine.T + (cos - 1.0) @ self.cosine.T
        dq = (cos * w) @ self.sine.T - (sin * w) @ self.cosine.T
        ddq = -(sin * w**2) @ self.sine.T - (cos * w**2) @ self.cosine.T
        return q, dq, ddq

    def start_rates(self) -> tuple[np.ndarray, np.ndarray]:
        """(q̇(0), q̈(0)) per joint: zero for a series that starts at rest."""
        w = 2.0 * np.pi / self.period * self.harmonics
        return self.sine @ w, -(self.cosine @ w**2)
