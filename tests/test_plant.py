"""Plant integration accuracy, friction, disturbances and sensors."""

import numpy as np
import pytest

from common.disturbance import KINDS, disturbance_table
from common.plant import Friction, RigidBodyPlant
from common.robots import load_robot
from common.sensors import Encoder, Tachometer


def final_state(robot_name: str, substeps: int, ticks: int = 300):
    robot = load_robot(robot_name)
    friction = Friction(np.full(robot.dof, 0.1), np.full(robot.dof, 0.2), 0.05)
    plant = RigidBodyPlant(robot, friction, robot.q_home + 0.3, np.full(robot.dof, 0.5), 1e-3, substeps)
    for k in range(ticks):
        plant.advance(np.sin(0.01 * k) * np.ones(robot.dof))
    return np.concatenate([plant.q, plant.dq])


@pytest.mark.parametrize("robot", ["two-link", "panda6"])
def test_rk4_converges_at_fourth_order_and_the_default_step_is_accurate(robot):
    reference = final_state(robot, 64)
    errors = [np.max(np.abs(final_state(robot, n) - reference)) for n in (1, 2, 4)]
    # Halving the step divides the error by ~16 (fourth order) until round-off.
    assert errors[0] / errors[1] > 10 and errors[1] / errors[2] > 10
    # The default, 4 sub-steps per 1 ms tick, is within a tenth of the Panda encoder's count.
    assert errors[2] < 1e-6


def test_free_swing_conserves_energy_without_friction():
    robot = load_robot("two-link")
    none = Friction(np.zeros(2), np.zeros(2))
    plant = RigidBodyPlant(robot, none, np.array([1.0, -0.5]), np.zeros(2), 1e-3, 4)

    def energy() -> float:
        q, dq = plant.q, plant.dq
        import pinocchio as pin
        return 0.5 * dq @ robot.mass(q) @ dq + pin.computePotentialEnergy(robot.model, robot.data, q)

    e0 = energy()
    for _ in range(2000):
        plant.advance(np.zeros(2))
    assert abs(energy() - e0) < 1e-8 * max(1.0, abs(e0))


def test_friction_opposes_motion():
    f = Friction(np.array([0.5]), np.array([1.0]), 0.01)
    assert f.torque(np.array([1.0]))[0] == pytest.approx(-1.5)
    assert f.torque(np.array([-1.0]))[0] == pytest.approx(1.5)
    assert f.torque(np.array([0.0]))[0] == 0.0


@pytest.mark.parametrize("kind", KINDS)
def test_every_disturbance_is_bounded_and_seeded(kind):
    magnitude = np.array([4.0, 0.5])
    table = disturbance_table(kind, magnitude, 5000, 1e-3, start=1.0, seed=3)
    assert table.shape == (5000, 2)
    assert np.all(np.abs(table) <= magnitude + 1e-12)
    np.testing.assert_array_equal(table, disturbance_table(kind, magnitude, 5000, 1e-3, start=1.0, seed=3))
    if kind != "none":
        assert np.max(np.abs(table[:, 0])) > 0.3 * magnitude[0]


def test_seeds_change_the_random_families_only():
    m = np.array([1.0])
    for kind in ("sinusoids", "noise"):
        assert not np.array_equal(disturbance_table(kind, m, 1000, 1e-3, seed=0), disturbance_table(kind, m, 1000, 1e-3, seed=1))
    step = disturbance_table("step", m, 3000, 1e-3, start=1.0)
    assert step[999, 0] == 0.0 and step[1000, 0] == 1.0


def test_band_limited_noise_has_no_power_far_above_its_bandwidth():
    table = disturbance_table("noise", np.array([1.0]), 20000, 1e-3, bandwidth=5.0, seed=0)[:, 0]
    spectrum = np.abs(np.fft.rfft(table)) ** 2
    freqs = np.fft.rfftfreq(table.size, 1e-3)
    assert spectrum[freqs > 50].sum() < 1e-3 * spectrum.sum()


def test_unknown_disturbance_kind_is_named():
    with pytest.raises(ValueError, match="unknown disturbance kind 'gust'"):
        disturbance_table("gust", np.ones(1), 10, 1e-3)


def test_encoder_quantises_and_tachometer_adds_seeded_noise():
    enc = Encoder(0.01)
    np.testing.assert_allclose(enc.read(np.array([0.123, -0.456])), [0.12, -0.46])
    assert np.array_equal(Encoder(0.0).read(np.array([0.123])), [0.123])
    a, b = Tachometer(np.array([0.1, 0.0]), 7), Tachometer(np.array([0.1, 0.0]), 7)
    readings = np.array([a.read(np.zeros(2)) for _ in range(5000)])
    assert 0.09 < readings[:, 0].std() < 0.11 and np.all(readings[:, 1] == 0)
    np.testing.assert_array_equal(readings[0], b.read(np.zeros(2)))
