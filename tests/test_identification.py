"""From a log to a better model: excitation, identification, the controller on the identified model, replay."""

import json
from pathlib import Path

import msgspec
import numpy as np
import pinocchio as pin
import pytest
from typer.testing import CliRunner

from ctm.cli import app
from ctm.common.identification import (IdentificationError, Samples, base_parameters, identify, nominal_parameters,
                                       physically_valid, samples_of)
from ctm.common.identified import IdentifiedModel
from ctm.common.loop import ControllerSide, run_loop
from ctm.common.replay import replay
from ctm.common.scenario import ScenarioError, from_dict, load_scenario, load_table
from ctm.common.setup import controller_of, physics_of, reference_of, robot_of
from ctm.common.trajectory import FourierSeries
from ctm.runtime.log import LogWriter, read_log
from ctm.services.gateway.drives import open_drive

runner = CliRunner()
PERIOD = 1e-3
VISCOUS = np.array([0.5, 0.5, 0.4, 0.2, 0.1, 0.05])
COULOMB = np.array([0.8, 0.7, 0.6, 0.4, 0.3, 0.2])


def series(dof: int, seed: int = 0, harmonics: int = 4, period: float = 5.0) -> FourierSeries:
    """A random series at rest at its start: the at-rest constraints by projection."""
    rng = np.random.default_rng(seed)
    l = np.arange(1, harmonics + 1, dtype=float)
    sine, cosine = rng.normal(size=(dof, harmonics)), rng.normal(size=(dof, harmonics))
    sine -= np.outer(sine @ l / (l @ l), l)
    cosine -= np.outer(cosine @ l**2 / (l**2 @ l**2), l**2)
    scale = 0.3 / np.abs(FourierSeries(period, sine, cosine).table(np.linspace(0, period, 500))[0]).max(axis=0)
    return FourierSeries(period, sine * scale[:, None], cosine * scale[:, None])


def test_fourier_series_starts_at_rest_and_its_derivatives_are_consistent():
    s = series(3)
    t = np.arange(0, 5.0, 1e-4)
    q, dq, ddq = s.table(t)
    assert np.allclose(q[0], 0) and np.allclose(dq[0], 0, atol=1e-12) and np.allclose(ddq[0], 0, atol=1e-12)
    assert np.allclose(np.gradient(q, t, axis=0)[1:-1], dq[1:-1], atol=1e-5)
    assert np.allclose(np.gradient(dq, t, axis=0)[1:-1], ddq[1:-1], atol=1e-4)
    assert np.allclose(s.table(np.array([5.0]))[0], 0, atol=1e-12)  # periodic


def excitation_table(s: FourierSeries, duration: float = 5.0) -> dict:
    _, table = load_table("paper-panda6")
    table["duration"] = duration
    table["trajectory"] = {"kind": "fourier", "period": s.period, "sine": s.sine.tolist(), "cosine": s.cosine.tolist()}
    return table


def test_a_fourier_scenario_is_a_reference_and_one_not_at_rest_is_refused():
    s = series(6)
    scenario = from_dict(excitation_table(s))
    robot = robot_of(scenario)
    q_d, dq_d, _ = reference_of(scenario, robot).table(np.array([0.0, 1.0]))
    assert np.allclose(q_d[0], robot.q_home) and np.allclose(dq_d[0], 0, atol=1e-12)
    assert np.allclose(q_d[1] - robot.q_home, s.table(np.array([1.0]))[0][0])
    table = excitation_table(s)
    table["trajectory"]["sine"][2][0] += 0.1
    with pytest.raises(ScenarioError, match=r"trajectory.sine: joint 3 does not start at rest"):
        reference_of(from_dict(table), robot)


def synthetic(robot, truth, s: FourierSeries, duration: float) -> Samples:
    """What a log of the true arm tracking `s` exactly would hold: q quantised like paper-panda6's encoder,
    the torque of the true model with friction."""
    t = np.arange(0.0, duration, PERIOD)
    q, dq, ddq = s.table(t)
    q = q + robot.q_home
    tau = np.array([pin.rnea(truth.model, truth.data, q[i], dq[i], ddq[i]) for i in range(t.size)])
    tau += VISCOUS * dq + COULOMB * np.sign(dq)
    return Samples(t, np.round(q / 1.2e-5) * 1.2e-5, tau)


@pytest.fixture(scope="module")
def panda6():
    scenario = load_scenario("paper-panda6")
    robot = robot_of(scenario)
    return scenario, robot, physics_of(scenario, robot, "pinocchio").robot


def test_identification_recovers_the_true_base_parameters_and_a_consistent_model(panda6):
    scenario, robot, truth = panda6
    ident = identify(robot, synthetic(robot, truth, series(6, 1, 5, 10.0), 10.0), PERIOD,
                     validation=synthetic(robot, truth, series(6, 2, 5, 10.0), 10.0))
    true_full = np.concatenate([nominal_parameters(truth)[:60], VISCOUS, COULOMB])
    true_base = ident.base.projection() @ true_full
    assert np.max(ident.held_out.percent) < 5.0  # another trajectory than the one it was fitted on
    assert np.max(ident.held_out_full.percent) < 5.0
    assert np.allclose(ident.full[60:66], VISCOUS, atol=0.03) and np.allclose(ident.full[66:], COULOMB, atol=0.03)
    close = np.abs(ident.theta - true_base) <= 0.05 * np.abs(true_base) + 5 * ident.std + 1e-3
    assert close.mean() > 0.9, [n for n, c in zip(ident.names, close) if not c]
    assert all(physically_valid(ident.full[10 * i: 10 * i + 10]) for i in range(robot.dof))
    assert ident.condition < 2000


def test_base_parameters_are_those_of_the_kinematics(panda6):
    _, robot, truth = panda6
    base = base_parameters(robot)
    assert base.independent.size == 48  # 36 rigid-body combinations and 12 friction coefficients on panda6
    assert np.array_equal(base.independent, base_parameters(truth).independent)


def test_a_log_that_does_not_move_a_joint_is_refused_naming_it(panda6):
    _, robot, truth = panda6
    s = series(6, 3, 5, 10.0)
    still = FourierSeries(s.period, s.sine.copy(), s.cosine.copy())
    still.sine[3], still.cosine[3] = 0.0, 0.0
    with pytest.raises(IdentificationError, match=r"does not excite panda_joint5"):
        identify(robot, synthetic(robot, truth, still, 10.0), PERIOD)


def test_no_applied_torques_and_too_short_are_refused(panda6):
    _, robot, truth = panda6
    t = np.arange(100) * PERIOD
    with pytest.raises(IdentificationError, match="no applied torques"):
        samples_of(t, np.zeros((100, 6)), np.full((100, 6), np.nan))
    short = synthetic(robot, truth, series(6), 0.3)
    with pytest.raises(IdentificationError, match="too short"):
        identify(robot, short, PERIOD)


def model_of(robot, truth) -> IdentifiedModel:
    full = nominal_parameters(truth)
    return IdentifiedModel(robot="panda6", joints=robot.joint_names, bodies=full[:60].reshape(6, 10).tolist(),
                           viscous=VISCOUS.tolist(), coulomb=COULOMB.tolist())


def test_control_model_replaces_the_controllers_bodies_not_the_plants(panda6, tmp_path):
    scenario, robot, truth = panda6
    path = tmp_path / "model.toml"
    path.write_bytes(msgspec.toml.encode(model_of(robot, truth)))
    chosen = load_scenario("paper-panda6", [f"control.model={path}"])
    law = controller_of(chosen)
    q, v = robot.q_home, np.full(6, 0.3)
    assert np.allclose(law.robot.mass(q), truth.mass(q)) and not np.allclose(law.robot.mass(q), robot.mass(q))
    assert np.allclose(physics_of(chosen, robot_of(chosen), "pinocchio").robot.mass(q), truth.mass(q))
    assert np.allclose(law.compensation(v), VISCOUS * v + COULOMB * np.tanh(v / 0.05))
    assert msgspec.json.decode(msgspec.json.encode(chosen)).get("control")["model"]["robot"] == "panda6"


def test_a_model_of_another_robot_is_one_line_and_exit_2(panda6, tmp_path):
    _, robot, truth = panda6
    path = tmp_path / "model.toml"
    path.write_bytes(msgspec.toml.encode(model_of(robot, truth)))
    result = runner.invoke(app, ["run", "paper-2link", "--inproc", "--set", f"control.model={path}"])
    assert result.exit_code == 2
    assert "control.model: identified for robot panda6" in result.output
    assert len(result.output.strip().splitlines()) == 1


def record(scenario, path: Path, states: list, edit=lambda state: state) -> None:
    """Run `scenario` in process into an MCAP (its States through `edit`), keeping the States as sent."""
    writer = LogWriter(path, scenario, "r1")

    def sink(kind, message, t):
        if kind == "state":
            states.append(message)
            message = edit(message)
        writer.write(kind, message, round(t * 1e9))

    run_loop(scenario, open_drive(scenario, robot_of(scenario).dof), sink)
    writer.close()


def test_replay_of_a_pm_log_with_ob_equals_a_live_ob_driven_by_the_same_states(tmp_path):
    scenario = load_scenario("paper-panda6", ["duration=1.0", "control.method=PM"])
    states: list = []
    record(scenario, tmp_path / "pm.mcap", states)
    live = ControllerSide(load_scenario("paper-panda6", ["duration=1.0", "control.method=OB"]))
    expected = np.array([live.step(state)[1].dq_hat for state in states])
    log = read_log(tmp_path / "pm.mcap")
    replayed = replay(from_dict(msgspec.to_builtins(scenario) | {
        "control": msgspec.to_builtins(scenario.control) | {"method": "OB"}}), log.states)
    assert replayed.dq_hat.shape == expected.shape
    assert np.max(np.abs(replayed.dq_hat - expected)) < 1e-9
    # replayed with its own method, the run is reproduced
    own = replay(scenario, log.states)
    assert np.max(np.abs(own.dq_hat - log.trace.dq_hat)) < 1e-9
    result = runner.invoke(app, ["replay", str(tmp_path / "pm.mcap"), "--method", "OB", "--json"])
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.stdout)
    truth = log.trace.dq
    assert np.allclose(metrics["rms_velocity_estimation_error"], np.sqrt(np.mean((truth - expected) ** 2, axis=0)))
    assert "not claimed" in metrics["absent"]["rms_tracking_error"] and "rms_tracking_error" not in metrics


def test_identify_refuses_a_log_without_applied_torques_in_one_line(tmp_path):
    scenario = load_scenario("paper-panda6", ["duration=0.5"])
    record(scenario, tmp_path / "blind.mcap", [], lambda s: msgspec.structs.replace(s, applied=[]))
    result = runner.invoke(app, ["identify", str(tmp_path / "blind.mcap"), "--out", str(tmp_path / "m.toml")])
    assert result.exit_code == 2
    assert "no applied torques" in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "m.toml").exists()


def test_a_designed_excitation_keeps_the_limits_and_starts_at_rest():
    from ctm.common.excitation import design
    from ctm.common.robots import load_robot

    robot = load_robot("two-link")
    found = design(robot, np.zeros(2), period=4.0, harmonics=3, amplitude=0.5, velocity_share=0.5, torque_share=0.2,
                   candidates=3, iterations=2, samples=100)
    q, dq, _ = found.series.table(np.linspace(0.0, 4.0, 2001))
    assert np.abs(q).max(axis=0).max() <= 0.5 + 1e-9
    assert np.all(np.abs(dq).max(axis=0) <= 0.5 * robot.model.velocityLimit + 1e-9)
    assert np.all(found.peak_torque <= 0.2 * robot.torque_limit + 1e-9)
    assert np.allclose(found.series.start_rates(), 0.0, atol=1e-9)
    assert 1.0 <= found.condition < 1e4


def test_ctm_excite_writes_a_scenario_that_runs_its_excitation(tmp_path):
    out = tmp_path / "excite.toml"
    result = runner.invoke(app, ["excite", "paper-2link", "--out", str(out), "--period", "4", "--harmonics", "3"])
    assert result.exit_code == 0, result.output
    assert "condition number" in result.output
    scenario = load_scenario(str(out))
    assert scenario.trajectory.kind == "fourier" and scenario.duration == 4.0
    reference = reference_of(scenario, robot_of(scenario))
    assert np.abs(reference.table(np.linspace(0, 4, 401))[1]).max() > 0.1  # it moves
    assert runner.invoke(app, ["excite", "paper-2link", "--out", str(out), "--period", "-1"]).exit_code == 2


def test_a_model_file_is_found_beside_its_scenario(panda6, tmp_path):
    _, robot, truth = panda6
    (tmp_path / "model.toml").write_bytes(msgspec.toml.encode(model_of(robot, truth)))
    (tmp_path / "arm.toml").write_text('robot = "panda6"\n[control]\nmodel = "model.toml"\n')
    scenario = load_scenario(str(tmp_path / "arm.toml"))
    assert scenario.control.model.bodies == model_of(robot, truth).bodies
    with pytest.raises(ScenarioError, match="control.model: .*missing.toml"):
        load_scenario(str(tmp_path / "arm.toml"), ["control.model=missing.toml"])


def test_ctm_gains_checks_the_inertia_error_an_identified_model_reveals(panda6, tmp_path):
    _, robot, truth = panda6
    path = tmp_path / "model.toml"
    path.write_bytes(msgspec.toml.encode(model_of(robot, truth)))
    result = runner.invoke(app, ["gains", "--wc", "30", "--wo", "50", "--method", "OB", "--model", str(path), "--json"])
    assert result.exit_code == 0, result.output
    found = json.loads(result.stdout)
    low, high = found["identified_inertia_scale"]
    assert low < 1.0 < high or low < high < 1.0  # the written-down model is off, one way or both
    assert found["identified_stable"] and len(found["identified_spectral_radius"]) == 2
    assert runner.invoke(app, ["gains", "--model", str(tmp_path / "none.toml")]).exit_code == 2


@pytest.mark.processes
def test_a_lockstep_run_over_zenoh_on_an_identified_model_reproduces_the_inprocess_run(panda6, tmp_path):
    """The model travels inside the scenario: the controller service cancels the same dynamics as in process."""
    from ctm.apps.inproc import run_inproc
    from ctm.apps.launch import run_distributed

    _, robot, truth = panda6
    path = tmp_path / "model.toml"
    path.write_bytes(msgspec.toml.encode(model_of(robot, truth)))
    scenario = load_scenario("paper-panda6", ["duration=0.3", "control.method=OB", f"control.model={path}"])
    result = run_distributed(scenario, tmp_path, progress=False)
    log, reference = read_log(Path(result.mcap)), run_inproc(scenario)
    for field in ("q", "dq_hat", "tau"):
        np.testing.assert_allclose(getattr(log.trace, field), getattr(reference, field), rtol=0, atol=1e-9, err_msg=field)
    assert result.model.robot == "panda6" and log.trace.scenario.control.model == scenario.control.model


def test_ctm_identify_on_an_excitation_log_writes_a_model_the_controller_runs_on(tmp_path):
    scenario = load_scenario("paper-panda6-excite", ["duration=6.0"])
    record(scenario, tmp_path / "excite.mcap", [])
    out = tmp_path / "model.toml"
    result = runner.invoke(app, ["identify", str(tmp_path / "excite.mcap"), "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    found = json.loads(result.stdout)
    assert found["physically_consistent"] and max(found["held_out_percent"]) < 5.0
    model = load_scenario("paper-panda6", [f"control.model={out}"]).control.model
    assert model.source == "r1" and len(model.base) == 48 and len(model.held_out) == 6
    assert np.allclose(model.coulomb, COULOMB, rtol=0.05)
