"""Scenarios: built-ins, overrides, and errors that name the field."""

import re
import subprocess
import sys
import warnings

import pytest

from ctm.common.scenario import ScenarioError, builtin_names, load_scenario, per_joint
from ctm.common.setup import controller_of, robot_of
from ctm.services.gateway.drives import open_drive


def test_builtins_load_and_build():
    assert {"paper-2link", "paper-panda6"} <= set(builtin_names())
    for name in builtin_names():
        scenario = load_scenario(name)
        robot = robot_of(scenario)
        controller_of(scenario, robot)
        open_drive(scenario, robot.dof)


def test_overrides_reach_nested_fields_with_toml_values():
    s = load_scenario("paper-2link", ["disturbance.kind=step", "disturbance.magnitude=[0.5, 0.1]",
                                      "control.method=OB", "duration=1"])
    assert s.disturbance.kind == "step" and s.disturbance.magnitude == [0.5, 0.1]
    assert s.control.method == "OB" and s.duration == 1.0


@pytest.mark.parametrize(("override", "message"), [
    ("control.wc=fast", "at `$.control.wc`"),
    ("control.method=XY", "at `$.control.method`"),
    ("disturbance.colour=red", "unknown field `colour` - at `$.disturbance`"),
    ("duration", "expected FIELD=VALUE"),
])
def test_bad_fields_are_named(override, message):
    with pytest.raises(ScenarioError, match=message.replace("$", r"\$").replace("[", r"\[")):
        load_scenario("paper-2link", [override])


def test_per_joint_length_is_checked_against_the_robot():
    with pytest.raises(ScenarioError, match="control.wc: expected 1 or 6 values"):
        controller_of(load_scenario("paper-panda6", ["control.wc=[1.0, 2.0]"]))
    assert list(per_joint(2.0, 3, "x")) == [2.0, 2.0, 2.0]


def test_bad_files_and_names(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("duration = = 3")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(str(bad))
    with pytest.raises(ScenarioError, match="unknown scenario 'paper-3link'"):
        load_scenario("paper-3link")
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(str(tmp_path / "missing.toml"))


def test_unstable_gains_are_refused_with_the_joint_and_figure():
    scenario = load_scenario("paper-2link", ["control.wc=500", "clock.delay=1"])
    with pytest.raises(ScenarioError, match=r"joint 1: sampled closed loop at 1000 Hz, delay 1, has spectral radius 1\.09"):
        controller_of(scenario)
    controller_of(load_scenario("paper-2link", ["control.wc=500", "clock.delay=1", "control.allow_unstable=true"]))


@pytest.mark.parametrize("gain, says", [
    ("control.wc=1e200", "control.wc: 1e+200 gives kp = inf"),
    ("control.wc=1e120", "has spectral radius 5e+233 ≥ 1"),
    ("control.wo=1e150", "A_L has an eigenvalue with real part 0 ≥ 0"),
])
def test_a_huge_gain_is_named_without_a_numerical_warning(gain: str, says: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow on the way is the answer, not something to print
        with pytest.raises(ScenarioError, match=re.escape(says)):
            controller_of(load_scenario("paper-2link", [gain]))


def test_cli_refuses_unstable_gains_unless_told_to_run_them():
    from typer.testing import CliRunner

    from ctm.cli import app

    args = ["run", "paper-2link", "--inproc", "--set", "control.wc=500", "--set", "clock.delay=1", "--set", "duration=0.05"]
    refused = CliRunner().invoke(app, args)
    assert refused.exit_code == 2 and "spectral radius 1.09" in refused.stderr
    # Run anyway, it goes to its end (degraded or not: the gateway clamps what the gains ask for).
    assert CliRunner().invoke(app, [*args, "--allow-unstable"]).exit_code in (0, 3)


@pytest.mark.processes
def test_cli_reports_a_bad_scenario_in_one_line_without_a_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[control]\nmethod = "PM"\nwc = "x"\n')
    done = subprocess.run([sys.executable, "-m", "ctm.cli", "run", str(bad), "--inproc"], capture_output=True, text=True)
    assert done.returncode == 2
    assert "$.control.wc" in done.stderr and "Traceback" not in done.stderr
