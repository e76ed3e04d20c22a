"""A payload from two identifications: a run of the arm without it, a run with it, the difference solved for
the payload's inertial parameters (ctm.common.payload, `ctm identify LOG --without BARE`)."""

import json
from pathlib import Path

import msgspec
import msgspec.toml
import numpy as np
import pinocchio as pin
import pytest
from typer.testing import CliRunner

from ctm.apps.identify import show_payload
from ctm.apps.pool import record_inproc
from ctm.cli import app
from ctm.common.identification import (BODY, BaseFit, IdentificationError, Samples, base_parameters, fit_base,
                                       samples_of)
from ctm.common.identified import IdentifiedPayload
from ctm.common.payload import identify_payload, undetermined
from ctm.common.scenario import load_scenario
from ctm.common.setup import physics_of, reference_of, robot_of

runner = CliRunner()
EXCITE = "paper-panda6-excite"
MASS = 0.5  # paper-panda6's payload [kg], at (0, 0, 0.05) m in the last joint's frame
RECORDED = 3.0  # [s] of the excitation recorded: the claims hold at this length with a wide margin (2 s excite
# too little for the identification to accept)


@pytest.fixture(scope="module")
def robot():
    return robot_of(load_scenario(EXCITE))


def test_the_payload_is_identifiable_from_a_difference_though_the_last_mass_is_no_base_parameter(robot):
    base = base_parameters(robot)
    last = BODY * (robot.dof - 1)
    assert last not in base.independent  # the last body's mass is regrouped into the bodies before it
    k_last = base.projection()[:, last: last + BODY]
    assert np.linalg.matrix_rank(k_last) == BODY  # but every payload parameter changes the base parameters
    mass, rest = k_last[:, 0], k_last[:, 1:]
    unexplained = mass - rest @ np.linalg.lstsq(rest, mass, rcond=None)[0]
    assert np.linalg.norm(unexplained) > 0.9 * np.linalg.norm(mass)  # and the mass apart from the other nine
    assert undetermined(k_last) == []


def test_a_planar_arm_cannot_give_a_payload_and_the_refusal_names_what_stays_open():
    two_link = robot_of(load_scenario("paper-2link"))
    k_last = base_parameters(two_link).projection()[:, BODY * (two_link.dof - 1): BODY * two_link.dof]
    assert undetermined(k_last) == ["my", "Ixx", "Ixy", "Ixz", "Iyz", "Izz"]
    base = base_parameters(two_link)
    fit = BaseFit(base, base.names(two_link), np.zeros(base.independent.size), np.eye(base.independent.size),
                  np.ones(two_link.dof), 1.0)
    with pytest.raises(IdentificationError, match="cannot determine the payload's my, Ixx, Ixy, Ixz, Iyz, Izz"):
        identify_payload(fit, fit, two_link.dof)


# A tool with an inertia of its own and its COM off every axis: 0.8 kg, a box of 8 × 6 × 12 cm
TOOL = pin.Inertia(0.8, np.array([0.03, -0.02, 0.08]), pin.Inertia.FromBox(0.8, 0.08, 0.06, 0.12).inertia)


def synthetic(robot, tool: pin.Inertia | None, duration: float = RECORDED) -> Samples:
    """What a log of paper-panda6's plant (without its payload, with `tool` on the last body) tracking the
    excitation exactly would hold: the encoder's quantised q, the true model's torque with the plant's friction."""
    scenario = load_scenario(EXCITE, ["mismatch.payload_mass=0"])
    model = physics_of(scenario, robot, "pinocchio").robot.model
    if tool is not None:
        model.inertias[model.njoints - 1] = model.inertias[model.njoints - 1] + tool
    data = model.createData()
    t = np.arange(0.0, duration, scenario.period)
    q, dq, ddq = reference_of(scenario, robot).table(t)
    tau = np.array([pin.rnea(model, data, q[i], dq[i], ddq[i]) for i in range(t.size)])
    friction = scenario.mismatch
    tau += np.asarray(friction.viscous) * dq + np.asarray(friction.coulomb) * np.sign(dq)
    step = scenario.sensors.encoder_resolution
    return Samples(t, np.round(q / step) * step, tau)


def test_the_difference_of_two_identifications_gives_the_payload_nothing_for_none_and_sees_a_swap(robot):
    period = load_scenario(EXCITE).period
    bare = fit_base(robot, synthetic(robot, None), period)[0]
    loaded = fit_base(robot, synthetic(robot, TOOL), period)[0]
    found = identify_payload(loaded, bare, robot.dof)
    assert abs(found.derived[0] - TOOL.mass) < 0.01 * TOOL.mass and 0.0 < found.derived_std[0] < 0.01 * TOOL.mass
    assert np.allclose(found.derived[1:4], TOOL.lever, atol=0.002)  # the COM, off every axis
    assert np.all(np.abs(found.derived[1:4] - TOOL.lever) < 5 * found.derived_std[1:4])
    assert found.chi2 < 1.0  # a payload on the last body explains the whole difference
    with pytest.raises(IdentificationError, match="are the two logs swapped"):
        identify_payload(bare, loaded, robot.dof)
    twin = fit_base(robot, synthetic(robot, None, RECORDED + 1.0), period)[0]  # the bare arm again, over more
    with pytest.raises(IdentificationError, match="differ by no payload the data can see"):
        identify_payload(twin, bare, robot.dof)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """paper-panda6's excitation recorded in process with its payload and without, and short runs of it, of
    another trajectory and of another robot (refused before they are identified from)."""
    folder = tmp_path_factory.mktemp("payload")
    runs = {"with": (EXCITE, [f"duration={RECORDED}"]),
            "bare": (EXCITE, [f"duration={RECORDED}", "mismatch.payload_mass=0"]),
            "short": (EXCITE, ["duration=0.3"]),
            "exponential": ("paper-panda6", ["duration=0.3", "mismatch.payload_mass=0"]),
            "two-link": ("paper-2link", ["duration=0.3"])}
    return {name: record_inproc(load_scenario(base, sets), folder / f"{name}.mcap", name)
            for name, (base, sets) in runs.items()}


def identify_cli(*arguments: str):
    return runner.invoke(app, ["identify", *map(str, arguments)])


def test_ctm_identify_without_finds_the_payload_of_a_recorded_run(logs, tmp_path, capsys):
    out = tmp_path / "payload.toml"
    result = identify_cli(logs["with"], "--without", logs["bare"], "--out", out, "--json")
    assert result.exit_code == 0, result.output
    found = json.loads(result.stdout)
    assert abs(found["mass"] - MASS) < 0.1 * MASS and 0.0 < found["mass_std"] < 0.02 * MASS
    assert abs(found["com"][2] - 0.05) < 0.005 and found["frame"] == "panda_joint7"
    written = msgspec.toml.decode(out.read_bytes(), type=IdentifiedPayload)  # the file is the typed payload
    assert written.mass == pytest.approx(found["mass"]) and written.source == "with with, without bare"
    show_payload(found)  # what the command prints without --json
    shown = capsys.readouterr().out
    assert "mass [kg]" in shown and f"{found['mass']:.5f}" in shown and "χ²/dof" in shown


def test_the_payload_on_mujocos_plant_from_two_runs_in_process(robot):
    """MuJoCo's own integration and friction model: its runs' traces straight into the fits (the log's path is
    the Pinocchio test's)."""
    from ctm.apps.inproc import run_inproc

    fits = []
    for mass in (MASS, 0.0):
        scenario = load_scenario(EXCITE, [f"duration={RECORDED}", "plant.drive=mujoco", f"mismatch.payload_mass={mass}"])
        trace = run_inproc(scenario)
        fits.append(fit_base(robot, samples_of(trace.t, trace.q_measured, trace.applied), scenario.period)[0])
    found = identify_payload(*fits, robot.dof)
    assert abs(found.derived[0] - MASS) < 0.1 * MASS and 0.0 < found.derived_std[0] < 0.02 * MASS
    assert abs(found.derived[3] - 0.05) < 0.005


@pytest.mark.parametrize("loaded, other, message", [
    ("short", "short", "the same run as the log"),
    ("exponential", "two-link", "a run of robot two-link, not panda6"),
    ("short", "exponential", "it follows another trajectory than the log"),
])
def test_two_logs_that_cannot_give_a_payload_are_refused_in_one_line(logs, tmp_path, loaded, other, message):
    out = tmp_path / "payload.toml"
    result = identify_cli(logs[loaded], "--without", logs[other], "--out", out)
    assert result.exit_code == 2, result.output
    assert message in result.output and len(result.output.strip().splitlines()) == 1, result.output
    assert not out.exists()


def test_without_beside_validate_or_holdout_and_a_missing_log_are_refused_in_one_line(logs, tmp_path):
    out = tmp_path / "payload.toml"
    for arguments, message in (((logs["short"], "--without", logs["bare"], "--validate", logs["bare"]), "drop one"),
                               ((logs["short"], "--without", logs["bare"], "--holdout", "0.2"), "--holdout judges"),
                               ((logs["short"], "--without", tmp_path / "none.mcap"), "no such file")):
        result = identify_cli(*arguments, "--out", out)
        assert result.exit_code == 2 and message in result.output, result.output
        assert len(result.output.strip().splitlines()) == 1
    assert not out.exists()


def test_fits_without_any_residual_are_refused_not_divided_by(robot):
    base = base_parameters(robot)
    exact = BaseFit(base, base.names(robot), np.zeros(base.independent.size),
                    np.zeros((base.independent.size,) * 2), np.ones(robot.dof), 1.0)
    with pytest.raises(IdentificationError, match="covariance is singular"):
        identify_payload(exact, exact, robot.dof)
