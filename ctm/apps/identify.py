"""`ctm identify`: an arm's dynamics from a recorded run (its measured positions and the torques the drive
applied), written as a model file that `control.model` puts under the controller."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Callable, NoReturn, Optional, TypeVar

import msgspec
import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ctm.common.identification import (CUTOFF, Identification, IdentificationError, Samples, fit_base, identify,
                                       physically_valid, samples_of)
from ctm.common.identified import BaseParameter, IdentifiedModel, IdentifiedPayload, JointFit, write_model
from ctm.common.payload import QUANTITIES, Payload, identify_payload
from ctm.common.scenario import ScenarioError
from ctm.runtime.log import Log, LogError, read_log


T = TypeVar("T")
HOLDOUT = 0.3  # share of the log kept back to judge an arm's model


def fail(message: str) -> NoReturn:
    Console(stderr=True, soft_wrap=True).print(f"[red]error:[/red] {message}", highlight=False)
    raise typer.Exit(2)


def log_samples(path: Path) -> tuple[Log, Samples]:
    log = read_log(path)
    trace = log.trace
    return log, samples_of(trace.t, trace.q_measured, trace.applied)


def model_of(identification: Identification, robot: str, joints: list[str], source: str) -> IdentifiedModel:
    dof = len(joints)
    full = identification.full
    return IdentifiedModel(
        robot=robot, joints=joints, bodies=full[: 10 * dof].reshape(dof, 10).tolist(),
        viscous=full[10 * dof: 11 * dof].tolist(), coulomb=full[11 * dof:].tolist(), source=source,
        condition=identification.condition,
        base=[BaseParameter(name=n, value=float(v), std=float(s))
              for n, v, s in zip(identification.names, identification.theta, identification.std)],
        held_out=[JointFit(joint=j, rms=float(r), percent=float(p))
                  for j, r, p in zip(joints, identification.held_out.rms, identification.held_out.percent)])


def summary(identification: Identification, joints: list[str], nominal_masses: np.ndarray, seconds: float) -> dict:
    dof = len(joints)
    bodies = identification.full[: 10 * dof].reshape(dof, 10)
    return {
        "base_parameters": len(identification.names),
        "condition": identification.condition,
        "physically_consistent": all(physically_valid(b) for b in bodies),
        "masses": bodies[:, 0].tolist(),
        "nominal_masses": nominal_masses.tolist(),
        "viscous": identification.full[10 * dof: 11 * dof].tolist(),
        "coulomb": identification.full[11 * dof:].tolist(),
        "training_rms": identification.training.rms.tolist(),
        "training_percent": identification.training.percent.tolist(),
        "held_out_rms": identification.held_out.rms.tolist(),
        "held_out_percent": identification.held_out.percent.tolist(),
        "held_out_full_percent": identification.held_out_full.percent.tolist(),
        "seconds": seconds,
    }


def command(
    log: Annotated[Path, typer.Argument(help="MCAP log of a run (an excitation run: `ctm excite`)", show_default=False)],
    out: Annotated[Path, typer.Option(help="the model file to write (TOML), for control.model; with --without, the "
                                          "payload's")],
    validate: Annotated[Optional[Path], typer.Option(
        help="judge the fit on this log (another run of the same arm) instead of the log's last --holdout")] = None,
    holdout: Annotated[Optional[float], typer.Option(
        help=f"share of the log kept back to judge the fit ({HOLDOUT:g} unless given)", show_default=False)] = None,
    cutoff: Annotated[float, typer.Option(help="the zero-phase low-pass cut-off [Hz]")] = CUTOFF,
    without: Annotated[Optional[Path], typer.Option(
        help="a log of the same arm and excitation without the tool: identify the tool (the payload LOG carries "
             "on the last body) from the difference of the two logs' base parameters, each fitted on the whole "
             "log, and write it to --out instead of a model")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON object")] = False,
) -> None:
    """Identify the arm's dynamics (base parameters by weighted least squares, friction per joint, a
    physically consistent full model) from the log's measured positions and applied torques.

    With --without, the payload instead: its mass, centre of mass and inertia with standard deviations.

    Exits 0 with the model written, 2 for a log that cannot be identified from (no applied torques, too
    short, not exciting a parameter: the line names it), or two that cannot give a payload."""
    from ctm.common.setup import robot_of  # the robot model: loaded by identification, not by `ctm`

    started = time.perf_counter()
    if without is not None and (validate is not None or holdout is not None):
        fail(f"{'--validate' if validate is not None else '--holdout'} judges an arm's model on data kept from its "
             "fit; with --without the result is a payload, fitted on both whole logs and judged by its standard "
             "deviations: drop one of them")
    holdout = HOLDOUT if holdout is None else holdout
    try:
        run, samples = log_samples(log)
        if without is not None:
            payload_command(log, run, samples, without, out, cutoff, as_json, started)
            return
        held = None if validate is None else log_samples(validate)
        scenario = run.trace.scenario
        robot = robot_of(scenario)
        if held is not None and held[0].trace.scenario.robot != scenario.robot:
            fail(f"--validate {validate}: a run of robot {held[0].trace.scenario.robot}, not {scenario.robot}")
        identification = identify(robot, samples, scenario.period, holdout, None if held is None else held[1], cutoff)
    except (LogError, IdentificationError, ScenarioError) as err:
        fail(f"{log}: {err}" if isinstance(err, IdentificationError) else str(err))
    joints = robot.joint_names
    model = model_of(identification, scenario.robot, joints, run.run_id)
    write_model(model, out, f"identified by `ctm identify` from {log.name} (run {run.run_id})")
    nominal = np.array([robot.model.inertias[i].mass for i in range(1, robot.model.njoints)])
    result = summary(identification, joints, nominal, time.perf_counter() - started) | {
        "log": str(log), "model": str(out), "held_out_from": str(validate) if validate else f"last {holdout:g} of the log"}
    if as_json:
        print(json.dumps(result))
        return
    show(result, joints)


def payload_command(log: Path, run: Log, samples: Samples, without: Path, out: Path, cutoff: float, as_json: bool,
                    started: float) -> None:
    """`ctm identify LOG --without BARE`: both identified alike, the payload from their difference."""
    from ctm.common.setup import robot_of

    bare_run, bare_samples = named(f"--without {without}", lambda: log_samples(without))
    scenario, bare_scenario = run.trace.scenario, bare_run.trace.scenario
    robot = robot_of(scenario)
    if (why := difference_refused(run, bare_run, robot.joint_names, robot_of(bare_scenario).joint_names)):
        fail(f"--without {without}: {why}")
    loaded = named(str(log), lambda: fit_base(robot, samples, scenario.period, cutoff)[0])
    bare = named(f"--without {without}", lambda: fit_base(robot, bare_samples, bare_scenario.period, cutoff)[0])
    payload = named(f"{log} against --without {without}", lambda: identify_payload(loaded, bare, robot.dof))
    found = payload_of(payload, scenario.robot, robot.joint_names[-1], f"with {run.run_id}, without {bare_run.run_id}")
    write_model(found, out, f"identified by `ctm identify {log.name} --without {without.name}`: the payload on the "
                            f"last body ({found.frame}'s frame)")
    result = msgspec.to_builtins(found) | {
        "physically_consistent": payload.physically_valid, "log": str(log), "without": str(without),
        "payload": str(out), "seconds": time.perf_counter() - started}
    if as_json:
        print(json.dumps(result))
        return
    show_payload(result)


def named(source: str, step: Callable[[], T]) -> T:
    """What `step` gives, or one line naming `source` and why it cannot be identified from, and exit 2."""
    try:
        return step()
    except IdentificationError as err:
        fail(f"{source}: {err}")


def difference_refused(run: Log, bare: Log, joints: list[str], bare_joints: list[str]) -> str:
    """Why two logs cannot give a payload by their difference, or "" if they can."""
    scenario, other = run.trace.scenario, bare.trace.scenario
    if run.run_id == bare.run_id:
        return f"the same run as the log ({run.run_id}): record one run with the payload and one without"
    if other.robot != scenario.robot:
        return f"a run of robot {other.robot}, not {scenario.robot}"
    if bare_joints != joints:
        return f"a run of joints {', '.join(bare_joints)}, not {', '.join(joints)}"
    if other.trajectory != scenario.trajectory or other.initial.q != scenario.initial.q:
        return ("it follows another trajectory than the log (trajectory or initial.q differ): run both with the same "
                "excitation scenario, so that what the model leaves out (filtering, friction's shape) cancels in the "
                "difference")
    return ""


def payload_of(payload: Payload, robot: str, frame: str, source: str) -> IdentifiedPayload:
    derived, std = payload.derived.tolist(), payload.derived_std.tolist()
    return IdentifiedPayload(
        robot=robot, frame=frame, mass=derived[0], mass_std=std[0], com=derived[1:4], com_std=std[1:4],
        inertia=derived[4:], inertia_std=std[4:], parameters=payload.parameters.tolist(),
        parameters_std=payload.std.tolist(), chi2=payload.chi2, source=source)


def show_payload(result: dict) -> None:
    console = Console()
    table = Table(title=f"payload on the last body ({result['frame']}'s frame)")
    for name in ("quantity", "value", "std"):
        table.add_column(name, justify="left" if name == "quantity" else "right")
    values = [result["mass"], *result["com"], *result["inertia"]]
    stds = [result["mass_std"], *result["com_std"], *result["inertia_std"]]
    units = ["kg", *["m"] * 3, *["kg·m²"] * 6]
    for name, unit, value, std in zip(QUANTITIES, units, values, stds):
        label = {"m": "mass", "cx": "COM x", "cy": "COM y", "cz": "COM z"}.get(name, f"{name} about the COM")
        table.add_row(escape(f"{label} [{unit}]"), f"{value:.5f}", f"{std:.5f}")
    console.print(table)
    consistent = ("physically consistent" if result["physically_consistent"] else
                  "not physically consistent as estimated (a near point mass lies on the boundary, within its "
                  "standard deviations of it)")
    console.print(f"the difference explained to χ²/dof {result['chi2']:.3g} (1 or below: the payload explains it); "
                  f"{consistent}; {result['seconds']:.1f} s", highlight=False)
    console.print(f"payload: {result['payload']}", highlight=False)


def show(result: dict, joints: list[str]) -> None:
    console = Console()
    table = Table(title=f"held-out fit ({result['held_out_from']})")
    for name in ("joint", "m [kg]", "m nominal", "F_v [N·m·s]", "F_c [N·m]", "fit [N·m]", "fit [%]"):
        table.add_column(escape(name), justify="left" if name == "joint" else "right")
    for j, joint in enumerate(joints):
        table.add_row(joint, f"{result['masses'][j]:.3f}", f"{result['nominal_masses'][j]:.3f}",
                      f"{result['viscous'][j]:.3f}", f"{result['coulomb'][j]:.3f}",
                      f"{result['held_out_rms'][j]:.4f}", f"{result['held_out_percent'][j]:.2f}")
    console.print(table)
    consistent = "physically consistent" if result["physically_consistent"] else "NOT physically consistent"
    console.print(f"{result['base_parameters']} base parameters, condition number {result['condition']:.1f}; "
                  f"full model {consistent}; {result['seconds']:.1f} s", highlight=False)
    console.print("a body's mass is a base parameter only where the kinematics separate it: the masses shown are "
                  "the consistent model's, the directions the data cannot see kept at the nominal", highlight=False)
    console.print(f"model: {result['model']}", highlight=False)
