"""The in-process run: the paper's comparisons, as `ctm run --inproc` prints them."""

import functools
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from ctm.common.metrics import evaluate
from ctm.common.result import RunResult
from ctm.common.scenario import load_scenario
from ctm.cli import app
from ctm.apps.inproc import run_inproc

runner = CliRunner()
KEYS = {"method", "steps", "rms_tracking_error", "steady_state_error", "rms_velocity_estimation_error"}


def run_json(*args: str) -> dict:
    """The run's metrics; its outcome may be `degraded` (CV on panda6: the gateway rate-clamps most of
    its noisy torques), which exits 3 and is still a run."""
    result = runner.invoke(app, ["run", *args, "--inproc", "--json"])
    metrics = json.loads(result.stdout)
    assert result.exit_code == (0 if metrics["outcome"] == "ok" else 3), result.output
    return metrics


@pytest.fixture(scope="module")
def paper_2link() -> dict[str, dict]:
    """PM's and OB's paper-2link, 4 s of it: OB's velocity-estimation error is 2.0 and 6.4 times PM's
    on joints 1 and 2 (2.9 and 6.9 at the scenario's 10 s)."""
    return {method: run_json("paper-2link", "--method", method, "--set", "duration=4") for method in ("PM", "OB")}


def test_json_has_the_documented_keys_per_joint(paper_2link):
    result = paper_2link["PM"]
    assert KEYS <= set(result) and result["steps"] == 4000 and result["method"] == "PM"
    assert all(len(result[k]) == 2 for k in KEYS - {"method", "steps"})


def test_table_output_names_the_metrics():
    result = runner.invoke(app, ["run", "paper-2link", "--inproc", "--set", "duration=0.3"])
    assert result.exit_code == 0
    assert "RMS velocity-estimation error [rad/s]" in result.stdout


def test_paper_2link_pm_estimates_velocity_better_than_ob_on_both_joints(paper_2link):
    pm, ob = (paper_2link[method]["rms_velocity_estimation_error"] for method in ("PM", "OB"))
    assert all(p < o for p, o in zip(pm, ob)), (pm, ob)


def test_paper_panda6_pm_has_the_lowest_tracking_errors_on_every_joint():
    results = {m: run_json("paper-panda6", "--method", m) for m in ("PM", "CV", "OB")}
    for metric in ("rms_tracking_error", "steady_state_error"):
        pm = np.array(results["PM"][metric])
        for other in ("CV", "OB"):
            assert np.all(pm < np.array(results[other][metric])), (metric, other, results)


UNDISTURBED = ("disturbance.kind=none", "initial.observer=measured", "duration=3")


@functools.cache
def undisturbed(*overrides: str) -> RunResult:
    """paper-2link without its disturbance, the observer started on the measurement, for 3 s (each run once)."""
    return evaluate(run_inproc(load_scenario("paper-2link", [*UNDISTURBED, *overrides])))


@pytest.mark.parametrize("method", ["CV", "FD", "OB", "CDL", "PM"])
def test_every_method_tracks_the_reference(method):
    assert max(undisturbed(f"control.method={method}").steady_state_error) < 0.01


def test_runs_are_deterministic():
    scenario = load_scenario("paper-panda6", ["duration=0.3", "control.method=CV"])
    a, b = run_inproc(scenario), run_inproc(scenario)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.dq_hat, b.dq_hat)


def test_one_sample_delay_runs_and_costs_accuracy():
    none, late = undisturbed("control.method=PM"), undisturbed("control.method=PM", "clock.delay=1")
    assert max(late.rms_tracking_error) < 0.05
    assert late.rms_tracking_error != none.rms_tracking_error
