"""Pinocchio's dynamics against MuJoCo, an independent engine, on the same URDFs and locks."""

import mujoco
import numpy as np
import pytest

from ctm.apps.inproc import run_inproc
from ctm.common.metrics import evaluate
from ctm.common.mujoco_model import MujocoPlant, load_mujoco
from ctm.common.plant import Friction, RigidBodyPlant
from ctm.common.robots import ROBOTS, load_robot
from ctm.common.scenario import load_scenario

MISMATCH = {"inertia_scale": np.array([1.1, 0.9, 1.15, 0.9, 1.1, 1.2]), "payload_mass": 0.5,
            "payload_com": np.array([0.0, 0.0, 0.05])}


def assert_same_dynamics(robot, model, rng, count: int = 20) -> None:
    data = mujoco.MjData(model)
    model.dof_damping[:] = 0.0  # the Panda URDF's <dynamics damping> is not rigid-body dynamics
    for _ in range(count):
        q, dq, tau = rng.uniform(-1, 1, robot.dof), rng.uniform(-1, 1, robot.dof), rng.uniform(-3, 3, robot.dof)
        data.qpos[:], data.qvel[:], data.qfrc_applied[:] = q, dq, tau
        mujoco.mj_forward(model, data)
        full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, full)
        np.testing.assert_allclose(full, robot.mass(q), atol=1e-10)
        np.testing.assert_allclose(data.qfrc_bias, robot.nonlinear(q, dq), atol=1e-10)
        np.testing.assert_allclose(data.qacc, robot.forward_dynamics(q, dq, tau), atol=1e-8)


@pytest.mark.parametrize("name", ROBOTS)
def test_mass_matrix_bias_and_forward_dynamics_agree_with_mujoco(name, rng):
    assert_same_dynamics(load_robot(name), load_mujoco(name), rng)


def test_mismatch_is_the_same_in_both_engines(rng):
    robot = load_robot("panda6")
    assert_same_dynamics(robot.perturbed(**MISMATCH), load_mujoco("panda6", **MISMATCH), rng)


def test_mujoco_plant_follows_the_pinocchio_plant_without_friction():
    robot = load_robot("panda6")
    zero = np.zeros(robot.dof)
    ours = RigidBodyPlant(robot, Friction(zero, zero), robot.q_home, zero, 1e-3, 4)
    theirs = MujocoPlant(load_mujoco("panda6"), robot.q_home, zero, 1e-3, 4, zero, zero)
    for k in range(500):
        tau = robot.gravity(ours.q) + np.sin(0.01 * k)
        ours.advance(tau)
        theirs.advance(tau)
    np.testing.assert_allclose(theirs.q, ours.q, atol=1e-9)


def test_a_paper_run_on_the_mujoco_plant_keeps_pm_ahead():
    base = ["plant.drive=mujoco", "duration=3"]
    pm = evaluate(run_inproc(load_scenario("paper-panda6", [*base, "control.method=PM"])))
    ob = evaluate(run_inproc(load_scenario("paper-panda6", [*base, "control.method=OB"])))
    assert all(p < o for p, o in zip(pm.rms_tracking_error, ob.rms_tracking_error))


def test_unknown_robot_for_mujoco_is_named():
    with pytest.raises(ValueError, match="unknown robot 'panda7'"):
        load_mujoco("panda7")
