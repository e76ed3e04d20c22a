"""Gain checks: the paper's continuous conditions and the sampled loop, through `ctm gains` too."""

import pytest
import json
import subprocess
import sys

import numpy as np
from typer.testing import CliRunner

from ctm.common.methods import Gains, make_estimate
from ctm.common.stability import check, transition_matrices
from ctm.cli import app

runner = CliRunner()


def gains_json(*args: str) -> tuple[int, dict]:
    result = runner.invoke(app, ["gains", "--json", *args])
    return result.exit_code, json.loads(result.stdout)


def test_paper_gains_pass_every_check():
    code, report = gains_json("--wc", "10", "--wo", "30", "--lpsi", "21600")
    assert code == 0
    assert report["continuous_stable"] and report["discrete_stable"]
    assert report["routh_bound"] == 2 * 30**3
    assert report["spectral_radius"] < 1


def test_routh_bound_violation_is_continuous_instability():
    code, report = gains_json("--wo", "30", "--lpsi", "60000")  # > 2·30³ = 54000
    assert code == 1 and not report["continuous_stable"]
    assert any("A_L" in line for line in report["failures"])


def test_continuous_stable_gains_that_the_one_sample_delay_destabilises():
    # ω_c = 500 rad/s: A_F is Hurwitz, and with no delay the 1 kHz loop is stable; one tick of
    # transport delay (what a real drive adds) makes it unstable.
    code, report = gains_json("--wc", "500", "--delay", "0")
    assert code == 0
    code, report = gains_json("--wc", "500", "--delay", "1")
    assert code == 1 and report["continuous_stable"] and not report["discrete_stable"]
    assert report["spectral_radius"] > 1.05


def test_forward_euler_of_a_fast_observer_is_unstable_where_exact_sampling_is_not():
    args = ["--wo", "1100", "--lpsi", str(0.9 * 2 * 1100**3)]
    assert gains_json(*args)[0] == 0
    code, report = gains_json(*args, "--discretisation", "euler")
    assert code == 1 and report["continuous_stable"] and not report["discrete_stable"]


def test_sampled_loop_with_exact_model_has_the_observer_poles_exactly():
    # Separation: with no delay the observer's poles exp(sT) appear unchanged in the loop.
    g = Gains.from_bandwidths(np.array([10.0]), np.array([30.0]), np.array([21600.0]))
    phi = transition_matrices(make_estimate("PM", g, 1e-3), g, 1e-3, 0)[0]
    loop = np.linalg.eigvals(phi)
    for pole in np.exp(np.roots([1, 60, 900, 21600]) * 1e-3):
        assert np.min(np.abs(loop - pole)) < 1e-8


def test_inertia_error_shrinks_the_margin():
    g = Gains.from_bandwidths(np.array([60.0]), np.array([110.0]), np.array([50000.0]))
    estimate = make_estimate("PM", g, 1e-3)
    radii = [check("PM", estimate, g, 1e-3, 1, beta).spectral_radius[0] for beta in (1.0, 3.0, 12.0)]
    assert radii[0] < 1 and radii[-1] > 1


def test_every_method_is_checked():
    g = Gains.from_bandwidths(np.array([30.0]), np.array([50.0]), np.array([10000.0]))
    for method in ("CV", "FD", "OB", "CDL", "PM"):
        assert check(method, make_estimate(method, g, 1e-3), g, 1e-3, 1).stable, method


@pytest.mark.processes
def test_the_console_script_exit_code():
    # The real entry point, as a user types it.
    done = subprocess.run([sys.executable, "-m", "ctm.cli", "gains", "--wc", "500", "--delay", "1"],
                          capture_output=True, text=True)
    assert done.returncode == 1 and "UNSTABLE" in done.stdout
