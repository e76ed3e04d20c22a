"""Pinocchio's dynamics against MuJoCo, an independent engine, on the same URDFs."""

import mujoco
import numpy as np
import pytest

from common.mujoco_model import load_mujoco
from common.robots import load_robot


@pytest.mark.parametrize("name", ["two-link", "panda"])
def test_mass_matrix_bias_and_forward_dynamics_agree_with_mujoco(name, rng):
    robot, model = load_robot(name), load_mujoco(name)
    data = mujoco.MjData(model)
    n = robot.dof  # the Panda's finger DoFs come after the arm's, held at 0 like Pinocchio's lock
    model.dof_damping[:] = 0.0  # the Panda URDF's <dynamics damping> is not rigid-body dynamics
    for _ in range(20):
        q, dq, tau = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-3, 3, n)
        data.qpos[:] = 0.0
        data.qvel[:] = 0.0
        data.qpos[:n], data.qvel[:n] = q, dq
        mujoco.mj_forward(model, data)
        full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, full)
        np.testing.assert_allclose(full[:n, :n], robot.mass(q), atol=1e-10)
        np.testing.assert_allclose(data.qfrc_bias[:n], robot.nonlinear(q, dq), atol=1e-10)
        if model.nv == n:
            data.qfrc_applied[:] = tau
            mujoco.mj_forward(model, data)
            np.testing.assert_allclose(data.qacc, robot.forward_dynamics(q, dq, tau), atol=1e-8)


def test_unknown_robot_for_mujoco_is_named():
    with pytest.raises(ValueError, match="no MuJoCo model for 'panda7'"):
        load_mujoco("panda7")
