"""Robot models: Pinocchio against the paper's closed form, the Panda variants against Table II."""

import numpy as np
import pytest

from ctm.common.robots import ROBOTS, TwoLinkParameters, load_robot, panda_urdf_path


def closed_form(q: np.ndarray, dq: np.ndarray, theta: np.ndarray):
    """M, V, G of the planar 2R arm (NOTES.md corrections: V in the standard form, G with q1 + q2)."""
    t1, t2, t3, t4, t5 = theta
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    m = np.array([[t1 + 2 * t3 * c2, t2 + t3 * c2], [t2 + t3 * c2, t2]])
    v = np.array([-t3 * s2 * (2 * dq[0] * dq[1] + dq[1] ** 2), t3 * s2 * dq[0] ** 2])
    g = np.array([t4 * np.sin(q[0] + q[1]) + t5 * np.sin(q[0]), t4 * np.sin(q[0] + q[1])])
    return m, v, g


def test_two_link_matches_the_paper_closed_form_at_random_states(rng):
    robot = load_robot("two-link")
    theta = TwoLinkParameters().theta()
    for _ in range(200):
        q, dq = rng.uniform(-np.pi, np.pi, 2), rng.uniform(-5, 5, 2)
        m, v, g = closed_form(q, dq, theta)
        np.testing.assert_allclose(robot.mass(q), m, atol=1e-9, rtol=0)
        np.testing.assert_allclose(robot.gravity(q), g, atol=1e-9, rtol=0)
        np.testing.assert_allclose(robot.nonlinear(q, dq) - robot.gravity(q), v, atol=1e-9, rtol=0)


def test_two_link_parameters_are_the_papers_theta():
    np.testing.assert_allclose(TwoLinkParameters().theta(), [0.0710, 0.01266, 0.001569, 0.07575, 0.7871], rtol=2e-3)


def test_forward_dynamics_inverts_the_equation_of_motion(rng):
    robot = load_robot("panda")
    q, dq, tau = rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7), rng.uniform(-5, 5, 7)
    ddq = robot.forward_dynamics(q, dq, tau)
    np.testing.assert_allclose(robot.mass(q) @ ddq + robot.nonlinear(q, dq), tau, atol=1e-9)


def test_panda6_is_the_papers_six_link_robot():
    robot = load_robot("panda6")
    masses = [robot.model.inertias[i].mass for i in range(1, robot.model.njoints)]
    np.testing.assert_allclose(masses, [5.6175, 3.2286, 3.5878, 1.2259, 1.6665, 0.7355], atol=2e-4)
    assert robot.joint_names == [f"panda_joint{i}" for i in (1, 3, 4, 5, 6, 7)]


def test_every_registered_robot_loads_with_limits_and_a_positive_definite_mass_matrix():
    for name in ROBOTS:
        robot = load_robot(name)
        assert robot.torque_limit.shape == (robot.dof,) and np.all(robot.torque_limit > 0)
        assert np.all(np.linalg.eigvalsh(robot.mass(robot.q_home)) > 0)


def test_a_urdf_path_loads_and_an_unknown_name_is_a_clear_error(tmp_path):
    assert load_robot(str(panda_urdf_path())).dof == 9  # fingers included: nothing locked
    with pytest.raises(ValueError, match="unknown robot 'nao'"):
        load_robot("nao")


def test_perturbed_robot_scales_inertia_and_carries_the_payload():
    robot = load_robot("two-link")
    heavier = robot.perturbed(np.array([2.0, 2.0]), 0.0, np.zeros(3))
    q = np.array([0.3, -0.4])
    np.testing.assert_allclose(heavier.mass(q), 2 * robot.mass(q), rtol=1e-12)
    loaded = robot.perturbed(np.ones(2), 0.1, np.array([0.0, 0.0, -0.1]))
    # A point mass 0.1 m down link 2 adds 0.1·9.81·0.1 N·m of gravity torque on joint 2 at q2 = π/2.
    extra = loaded.gravity(np.array([0.0, np.pi / 2])) - robot.gravity(np.array([0.0, np.pi / 2]))
    np.testing.assert_allclose(extra[1], 0.1 * 9.81 * 0.1, rtol=1e-9)
