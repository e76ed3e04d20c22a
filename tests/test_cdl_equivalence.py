"""NOTES.md: CDL with Ψ = −N Q, Q = γ/p(s), has PM's disturbance-to-position response on the
linear nominal model; on the sampled implementations the two agree to within the sampling error."""

import numpy as np
from scipy import signal

from ctm.common.methods import Gains, cdl_filter, make_estimate
from ctm.common.stability import transition_matrices

KP, KV, LP, LV, LPSI = 100.0, 20.0, 60.0, 900.0, 21600.0


def frequency_response(a, b, c, omegas):
    return np.array([(c @ np.linalg.solve(1j * w * np.eye(a.shape[0]) - a, b)).item() for w in omegas])


def pm_closed_loop():
    # states: q, v, q̂, v̂, z;  ν = −K_p q − K_v v̂ + u_ψ, u_ψ = −L_ψ z; observer input ν − u_ψ
    a = np.array([
        [0, 1, 0, 0, 0],
        [-KP, 0, 0, -KV, -LPSI],
        [LP, 0, -LP, 1, 0],
        [-KP + LV, 0, -LV, -KV, 0],
        [1, 0, -1, 0, 0],
    ], dtype=float)
    return a, np.array([[0], [1], [0], [0], [0.0]]), np.array([[1.0, 0, 0, 0, 0]])


def cdl_closed_loop():
    num, den = cdl_filter(LP, LV, KV, LPSI)
    fa, fb, fc, fd = signal.tf2ss(num, den)
    assert np.allclose(fd, 0)
    n = fa.shape[0]
    # states: q, v, q̂, v̂, ξ;  u_ψ = C_ψ ξ, ξ̇ = A_ψ ξ + B_ψ (q − q̂); observer input ν (with u_ψ)
    a = np.zeros((4 + n, 4 + n))
    a[0, 1] = 1
    a[1, [0, 3]] = [-KP, -KV]
    a[1, 4:] = fc[0]
    a[2, [0, 2, 3]] = [LP, -LP, 1]
    a[3, [0, 2, 3]] = [-KP + LV, -LV, -KV]
    a[3, 4:] = fc[0]
    a[4:, 0] = fb[:, 0]
    a[4:, 2] = -fb[:, 0]
    a[4:, 4:] = fa
    b = np.zeros((4 + n, 1))
    b[1, 0] = 1
    c = np.zeros((1, 4 + n))
    c[0, 0] = 1
    return a, b, c


def test_continuous_cdl_and_pm_have_the_same_disturbance_response():
    omegas = np.logspace(-2, 3, 60)
    pm, cdl = frequency_response(*pm_closed_loop(), omegas), frequency_response(*cdl_closed_loop(), omegas)
    np.testing.assert_allclose(cdl, pm, rtol=1e-7)
    assert np.all(np.linalg.eigvals(cdl_closed_loop()[0]).real < 0)


def test_an_integrator_psi_in_the_conventional_structure_is_not_what_cdl_uses():
    # Remark 1: Ψ must be a stable filter; ours has all poles in the open left half-plane.
    assert np.all(np.roots(cdl_filter(LP, LV, KV, LPSI)[1]).real < 0)


def disturbance_response(method: str, steps: int = 3000, period: float = 1e-3) -> np.ndarray:
    """q(k) of the sampled loop (the code that runs the robot) under a unit acceleration step."""
    gains = Gains(np.array([KP]), np.array([KV]), np.array([LP]), np.array([LV]), np.array([LPSI]))
    phi = transition_matrices(make_estimate(method, gains, period), gains, period, 0)[0]
    # A constant disturbance w enters the plant as B w each tick: q̇ += T w, q += T²/2 w.
    z, forced, out = np.zeros(phi.shape[0]), np.zeros(phi.shape[0]), []
    forced[:2] = [period**2 / 2, period]
    for _ in range(steps):
        z = phi @ z + forced
        out.append(z[0])
    return np.array(out)


def test_sampled_cdl_tracks_pm_under_a_constant_disturbance():
    pm, cdl, ob = (disturbance_response(m) for m in ("PM", "CDL", "OB"))
    assert np.max(np.abs(cdl - pm)) < 0.05 * np.max(np.abs(pm))
    assert abs(pm[-1]) < 1e-3 * np.max(np.abs(pm)) and abs(cdl[-1]) < 1e-3 * np.max(np.abs(pm))
    assert abs(ob[-1]) > 0.5 / KP  # OB keeps a steady offset w/K_p; both dual loops remove it
