"""Joint friction: viscous plus smoothed Coulomb, per joint, as the simulated plant has it and as a controller
on an identified model compensates it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Friction:
    """τ_f = −(f_v q̇ + f_c tanh(q̇/ε)): viscous plus smoothed Coulomb friction, per joint."""

    viscous: np.ndarray
    coulomb: np.ndarray
    smoothing: float = 0.01

    def torque(self, dq: np.ndarray) -> np.ndarray:
        return -(self.viscous * dq + self.coulomb * np.tanh(dq / self.smoothing))
