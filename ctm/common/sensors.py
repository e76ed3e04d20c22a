"""Sensor models: encoder quantisation of q, tachometer noise on the measured q̇."""

from __future__ import annotations

import numpy as np


class Encoder:
    """Positions rounded to the nearest count of `resolution` rad (0: exact)."""

    def __init__(self, resolution: float) -> None:
        self.resolution = resolution

    def read(self, q: np.ndarray) -> np.ndarray:
        if self.resolution <= 0.0:
            return q.copy()
        return np.round(q / self.resolution) * self.resolution


class Tachometer:
    """Velocities with additive white Gaussian noise of standard deviation `sigma` per joint."""

    def __init__(self, sigma: np.ndarray, seed: int) -> None:
        self.sigma = sigma
        self.rng = np.random.default_rng(seed)

    def read(self, dq: np.ndarray) -> np.ndarray:
        return dq + self.sigma * self.rng.standard_normal(dq.size)
