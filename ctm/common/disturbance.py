"""External disturbance torques τ_d, one row per tick, each family bounded per joint by a magnitude.

The torque is held over each tick (evaluated at t_k), so a whole run's disturbance is drawn at
once from its seed: the same scenario and seed give the same τ_d in every process.
"""

from __future__ import annotations

import numpy as np

KINDS = ("none", "constant", "step", "sinusoids", "noise")


def disturbance_table(
    kind: str,
    magnitude: np.ndarray,
    steps: int,
    period: float,
    *,
    start: float = 0.0,
    frequencies: list[float] | None = None,
    bandwidth: float = 5.0,
    seed: int = 0,
) -> np.ndarray:
    """τ_d for ticks 0 … steps−1, shape (steps, joints), with |τ_d[:, j]| ≤ magnitude[j]."""
    t = np.arange(steps) * period
    dof = magnitude.size
    rng = np.random.default_rng(seed)
    if kind == "none":
        shape = np.zeros((steps, dof))
    elif kind == "constant":
        shape = np.ones((steps, dof))
    elif kind == "step":
        shape = np.repeat((t >= start)[:, None], dof, axis=1).astype(float)
    elif kind == "sinusoids":
        freqs = np.asarray(frequencies or [0.5, 1.3, 2.9], dtype=float)
        phases = rng.uniform(0.0, 2.0 * np.pi, size=(dof, freqs.size))
        waves = np.sin(2.0 * np.pi * freqs[None, None, :] * t[:, None, None] + phases[None, :, :])
        # Equal amplitudes summing to one: the bound holds whatever the phases.
        shape = waves.sum(axis=2) / freqs.size
    elif kind == "noise":
        from scipy import signal  # only this family needs it

        white = rng.standard_normal((steps, dof))
        b, a = signal.butter(2, min(bandwidth * 2.0 * period, 0.99))
        filtered = signal.lfilter(b, a, white, axis=0)
        peak = np.max(np.abs(filtered), axis=0)
        shape = filtered / np.where(peak > 0, peak, 1.0)
    else:
        raise ValueError(f"unknown disturbance kind {kind!r}: use one of {', '.join(KINDS)}")
    return shape * magnitude[None, :]
