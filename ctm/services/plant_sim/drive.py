"""The simulators as drives: the scenario's robot with its model mismatch, friction, disturbance
and sensors, on Pinocchio or on MuJoCo, behind the same gateway runtime as real hardware.

`write(tau)` integrates the tick [t_k, t_{k+1}) with `tau` plus the scenario's external torque
τ_d held, so a simulator steps as fast as the loop goes (lockstep) or once per wall-clock tick
(realtime). Its safe state is a position hold where the hold began, as a drive's quick stop
holds: gravity compensation (of the nominal model) plus a joint stiffness and damping.
Only a simulator knows the truth, which the runtime logs for evaluation.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from ctm.common.drive import Drive, GroundTruth, Reading
from ctm.common.scenario import Scenario, ScenarioError, per_joint
from ctm.common.setup import disturbance_of, physics_of, robot_of, sensors_of


class Simulator(Drive):
    measures_velocity = True  # a tachometer, where the scenario's method reads one (CV)
    steps = True
    has_truth = True
    engine: ClassVar[str]

    def __init__(self, scenario: Scenario) -> None:
        super().__init__(scenario)
        self.nominal = robot_of(scenario)
        dof = self.nominal.dof
        self.physics = physics_of(scenario, self.nominal, self.engine)
        self.tau_d = disturbance_of(scenario, dof)
        self.encoder, self.tachometer = sensors_of(scenario, dof)
        self.stiffness = per_joint(scenario.plant.safe_stiffness, dof, "plant.safe_stiffness")
        self.damping = per_joint(scenario.plant.safe_damping, dof, "plant.safe_damping")
        self.held_at: np.ndarray | None = None  # where the current hold began
        self.joints = self.nominal.joint_names
        self.torque_limit = self.nominal.torque_limit
        self.k = 0

    @classmethod
    def check_options(cls, options: dict[str, object]) -> None:
        if options:  # a simulator's settings are the scenario's own fields
            raise ScenarioError(f"plant.options: drive {cls.engine} takes no options, got {', '.join(sorted(options))}")

    def read(self) -> Reading:
        dq = None if self.tachometer is None else self.tachometer.read(self.physics.dq)
        return Reading(self.encoder.read(self.physics.q), dq)

    def write(self, tau: np.ndarray) -> None:
        self.held_at = None
        self._advance(tau)

    def hold(self) -> np.ndarray:
        q, dq = self.physics.q, self.physics.dq
        if self.held_at is None:
            self.held_at = q
        tau = self.nominal.gravity(q) + self.stiffness * (self.held_at - q) - self.damping * dq
        tau = np.clip(tau, -self.torque_limit, self.torque_limit)
        self._advance(tau)
        return tau

    def _advance(self, tau: np.ndarray) -> None:
        # A hold after the last tick (a run stopped as it ended) keeps the last tick's disturbance.
        self.physics.advance(tau + self.tau_d[min(self.k, len(self.tau_d) - 1)])
        self.k += 1

    def ground_truth(self) -> GroundTruth:
        return GroundTruth(self.physics.q, self.physics.dq, self.tau_d[self.k])


class PinocchioSimulator(Simulator):
    """The scenario's arm on Pinocchio's forward dynamics, integrated by ETDRK4, smoothed Coulomb friction."""

    engine = "pinocchio"
    description = __doc__


class MujocoSimulator(Simulator):
    """The scenario's arm in MuJoCo, an independent engine: its RK4, joint damping and dry friction."""

    engine = "mujoco"
    description = __doc__
