"""The five velocity sources, on the per-joint linear plant they are designed for."""

import numpy as np
import pytest

from ctm.common.discretisation import integrator_chain, sampled_observer
from ctm.common.methods import Gains, make_estimate

T = 1e-3
GAINS = Gains.from_bandwidths(np.array([10.0, 30.0]), np.array([30.0, 50.0]), np.array([21600.0, 10000.0]))


def test_exact_discretisation_puts_the_observer_poles_at_exp_sT():
    for gains in ([60.0, 900.0], [60.0, 900.0, 21600.0], [220.0, 12100.0, 50000.0]):
        observer = sampled_observer(gains, T)
        expected = np.sort_complex(np.exp(np.roots([1.0, *gains]) * T))
        np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(observer.error_dynamics)), expected, atol=1e-7)


def test_zoh_model_is_the_exact_chain_of_integrators():
    a, b = integrator_chain(3, T)
    np.testing.assert_allclose(a, [[1, T, T**2 / 2], [0, 1, T], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(b[:, 0], [T**2 / 2, T, 0], atol=1e-15)


def simulate(method: str, disturbance: float, steps: int = 4000, noise: float = 0.0, seed: int = 0):
    """Drive a method open-loop with a known acceleration input on the exact sampled plant;
    returns the true and estimated velocities and the robust signals per tick."""
    rng = np.random.default_rng(seed)
    estimate = make_estimate(method, GAINS, T)
    a, b = integrator_chain(2, T)
    x = np.zeros((2, 2))  # joint, [q, q̇]
    x[:, 0] = [0.1, -0.05]
    state = estimate.initial(x[:, 0], np.zeros(2))
    nu = np.zeros(2)
    true_v, est_v, u_psi_all = [], [], []
    for k in range(steps):
        dq = x[:, 1] + noise * rng.standard_normal(2)
        state, q_hat, v_hat, u_psi = estimate.update(state, x[:, 0].copy(), dq, nu)
        true_v.append(x[:, 1].copy()), est_v.append(v_hat), u_psi_all.append(u_psi)
        nu = np.sin(2 * np.pi * 0.5 * k * T) * np.ones(2) + u_psi
        x = x @ a.T + (nu + disturbance)[:, None] * b[:, 0][None, :]
    return np.array(true_v), np.array(est_v), np.array(u_psi_all)


@pytest.mark.parametrize("method", ["OB", "PM", "CDL"])
def test_observers_converge_from_a_wrong_initial_state(method):
    true_v, est_v, _ = simulate(method, disturbance=0.0)
    assert np.max(np.abs(true_v[-500:] - est_v[-500:])) < 1e-6


def test_pm_estimates_a_constant_disturbance_and_ob_does_not():
    w = 5.0
    true_v, est_v, u_psi = simulate("PM", disturbance=w)
    np.testing.assert_allclose(u_psi[-1], -w, rtol=1e-4)  # −u_ψ is the disturbance estimate
    assert np.max(np.abs(true_v[-500:] - est_v[-500:])) < 1e-5
    true_v, est_v, _ = simulate("OB", disturbance=w)
    # OB's velocity estimate stays biased by about w / L_p·(…): (13) in steady state gives 2w/ω_o.
    np.testing.assert_allclose(np.abs(true_v[-1] - est_v[-1]), 2 * w / np.array([30.0, 50.0]), rtol=0.05)


def test_cv_passes_the_tachometer_through_and_needs_one():
    true_v, est_v, _ = simulate("CV", disturbance=0.0, noise=0.01)
    assert 0.008 < np.std(est_v - true_v) < 0.012
    estimate = make_estimate("CV", GAINS, T)
    with pytest.raises(ValueError, match="needs measured velocities"):
        estimate.update(estimate.initial(np.zeros(2), np.zeros(2)), np.zeros(2), None, np.zeros(2))


def test_fd_tracks_a_slow_velocity_with_the_low_pass_lag():
    true_v, est_v, _ = simulate("FD", disturbance=0.0)
    error = np.abs(true_v[-1000:] - est_v[-1000:])
    # A 100 Hz first-order filter lags by ~1/(2π·100) s plus half a sample of the difference.
    assert np.max(error) < 2e-3 * np.max(np.abs(true_v[-1000:])) + 2e-3


def test_unknown_method_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown method 'XX'"):
        make_estimate("XX", GAINS, T)
