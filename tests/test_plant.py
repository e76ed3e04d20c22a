"""Plant integration accuracy, friction, disturbances and sensors."""

import numpy as np
import pinocchio as pin
import pytest
from scipy.integrate import solve_ivp

import ctm.common.plant as plant_module
from ctm.common.disturbance import KINDS, disturbance_table
from ctm.common.plant import Friction, RigidBodyPlant
from ctm.common.robots import load_robot
from ctm.common.scenario import load_scenario
from ctm.common.sensors import Encoder, Tachometer

TICKS, PERIOD = 300, 1e-3
BOUND = 1e-6  # a tenth of the Panda encoder's count, in q and in q̇


def case(name: str):
    """(robot, friction, q0, q̇0, torque per tick): the smooth cases the RK4 plant was tested on
    (ε = 0.05, f_c = 0.2), and paper-panda6's true arm and friction (ε = 0.01, f_c up to 0.8) with
    gravity held and torques that reverse the joints (stick-slip) or that keep them at rest."""
    k = np.arange(TICKS)
    if name.startswith("smooth"):
        robot = load_robot(name.split()[1])
        friction = Friction(np.full(robot.dof, 0.1), np.full(robot.dof, 0.2), 0.05)
        return robot, friction, robot.q_home + 0.3, np.full(robot.dof, 0.5), np.sin(0.01 * k)[:, None] * np.ones(robot.dof)
    m = load_scenario("paper-panda6").mismatch
    nominal = load_robot("panda6")
    robot = nominal.perturbed(np.array(m.inertia_scale), m.payload_mass, np.array(m.payload_com))
    friction = Friction(np.array(m.viscous), np.array(m.coulomb), m.coulomb_smoothing)
    held = robot.gravity(nominal.q_home)
    if name == "stick-slip":
        torques = held + np.sin(2 * np.pi * 2.0 * PERIOD * k[:, None] + np.arange(robot.dof))
    else:  # below the Coulomb level, a new value each tick: the fast friction mode kicked every tick
        torques = held + np.random.default_rng(0).uniform(-0.3, 0.3, (TICKS, robot.dof)) * friction.coulomb
    return robot, friction, nominal.q_home, np.zeros(robot.dof), torques


def reference(robot, friction, q0, dq0, torques) -> np.ndarray:
    """(q, q̇) after the ticks by scipy's DOP853 at rtol = atol = 1e-12 (within 1e-11 of itself at 1e-11)."""
    model, data, n = robot.model, robot.model.createData(), robot.dof
    y = np.concatenate([q0, dq0])
    for tau in torques:
        def rhs(_t: float, y: np.ndarray, tau=tau) -> np.ndarray:
            return np.concatenate([y[n:], pin.aba(model, data, y[:n], y[n:], tau + friction.torque(y[n:]))])
        y = solve_ivp(rhs, (0.0, PERIOD), y, method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
    return y


def simulated(robot, friction, q0, dq0, torques, substeps=None) -> np.ndarray:
    plant = RigidBodyPlant(robot, friction, q0, dq0, PERIOD, substeps)
    for tau in torques:
        plant.advance(tau)
    return np.concatenate([plant.q, plant.dq])


CASES = ["smooth two-link", "smooth panda6", "stick-slip", "held"]
_references = {}


def error(name: str, substeps=None) -> float:
    c = case(name)
    if name not in _references:
        _references[name] = reference(*c)
    return np.max(np.abs(simulated(*c, substeps) - _references[name]))


@pytest.mark.parametrize("name", CASES)
def test_the_default_step_is_within_a_tenth_of_an_encoder_count_of_a_fine_reference(name):
    # The RK4 plant (4 sub-steps) this replaced was at 1.4e-5 on stick-slip and 2.0e-6 on held.
    assert error(name) < BOUND


@pytest.mark.parametrize("name, substeps", [("smooth two-link", (1, 2)), ("held", (1, 2, 4))])
def test_steps_converge_at_fourth_order_without_halving(name, substeps, monkeypatch):
    monkeypatch.setattr(plant_module, "TOLERANCE", np.inf)
    errors = [error(name, n) for n in substeps]
    # Halving the step divides the error by ~16, with the stiff friction (held) as without.
    assert all(coarse / fine > 10 for coarse, fine in zip(errors, errors[1:]))


def test_halving_where_the_estimate_asks_is_what_resolves_stick_slip(monkeypatch):
    assert error("stick-slip") < BOUND
    monkeypatch.setattr(plant_module, "TOLERANCE", np.inf)
    assert error("stick-slip", 1) > 1e3 * BOUND  # one step per tick through every velocity reversal


def test_the_same_inputs_give_the_same_bits():
    runs = [simulated(*case("stick-slip")) for _ in range(2)]
    assert np.array_equal(runs[0], runs[1])


def test_free_swing_conserves_energy_without_friction():
    robot = load_robot("two-link")
    none = Friction(np.zeros(2), np.zeros(2))
    plant = RigidBodyPlant(robot, none, np.array([1.0, -0.5]), np.zeros(2), PERIOD)

    def energy() -> float:
        q, dq = plant.q, plant.dq
        return 0.5 * dq @ robot.mass(q) @ dq + pin.computePotentialEnergy(robot.model, robot.data, q)

    e0 = energy()
    for _ in range(2000):
        plant.advance(np.zeros(2))
    assert abs(energy() - e0) < 1e-11 * max(1.0, abs(e0))  # 1.4e-13 here; explicit Euler drifts by 8e-3


def test_phi_rows_are_hyp1f1s_and_stay_cheap_however_stiff_the_friction():
    from scipy.special import hyp1f1

    x = -np.logspace(-9, 6, 200) * np.ones((7, 1))
    want = hyp1f1(1.0, plant_module._PHI_K, x)
    np.testing.assert_allclose(plant_module.phi_rows(x), want, rtol=1e-14, atol=0.0)
    # A viscous friction of 1e15 N·m·s/rad puts x = −hλ beyond −1e13, where hyp1f1 takes seconds per call:
    # the plant's tick must stay a tick (a stiff friction is a valid scenario, not a hang).
    robot = load_robot("two-link")
    stiff = RigidBodyPlant(robot, Friction(np.full(2, 1e15), np.zeros(2)), np.array([0.3, -0.2]), np.ones(2), PERIOD)
    stiff.advance(np.zeros(2))
    assert np.all(np.isfinite(stiff.q)) and np.all(np.abs(stiff.dq) < 1e-6)  # stopped dead within the tick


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
