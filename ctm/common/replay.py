"""Another method's estimator driven open loop through a recorded run: the run's States (measured
positions, the torques the drive applied) in, the method's estimates out.

The method's controller answers every State as it would live, but its torques are never applied: the
applied torque of each State differs from what it sent, so it maps that torque to the acceleration
command it amounts to in its own model, at its own previous estimate (as a live controller does with a
torque the gateway changed: `ComputedTorque.applied_command`). Replaying a run with its own method
therefore reproduces it. Closed-loop behaviour (tracking) cannot be replayed: the arm moved as the
recorded method made it move.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ctm.common.loop import ControllerSide
from ctm.common.messages import State
from ctm.common.scenario import Scenario


@dataclass(frozen=True)
class Replayed:
    seq: np.ndarray
    q_hat: np.ndarray
    dq_hat: np.ndarray
    u_psi: np.ndarray


def replay(scenario: Scenario, states: Sequence[State]) -> Replayed:
    """The estimates of `scenario`'s method, State by State."""
    side = ControllerSide(scenario)
    rows = [side.step(state)[1] for state in states]
    return Replayed(np.array([s.seq for s in states]), np.array([r.q_hat for r in rows]),
                    np.array([r.dq_hat for r in rows]), np.array([r.u_psi for r in rows]))
