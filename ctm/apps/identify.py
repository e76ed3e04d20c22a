"""`ctm identify`: an arm's dynamics from a recorded run (its measured positions and the torques the drive
applied), written as a model file that `control.model` puts under the controller."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ctm.common.identification import (CUTOFF, Identification, IdentificationError, Samples, identify, physically_valid,
                                       samples_of)
from ctm.common.identified import BaseParameter, IdentifiedModel, JointFit, write_model
from ctm.common.scenario import ScenarioError
from ctm.runtime.log import Log, LogError, read_log


def fail(message: str) -> None:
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
    out: Annotated[Path, typer.Option(help="the model file to write (TOML), for control.model")],
    validate: Annotated[Optional[Path], typer.Option(
        help="judge the fit on this log (another run of the same arm) instead of the log's last --holdout")] = None,
    holdout: Annotated[float, typer.Option(help="share of the log kept back to judge the fit")] = 0.3,
    cutoff: Annotated[float, typer.Option(help="the zero-phase low-pass cut-off [Hz]")] = CUTOFF,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON object")] = False,
) -> None:
    """Identify the arm's dynamics (base parameters by weighted least squares, friction per joint, a
    physically consistent full model) from the log's measured positions and applied torques.

    Exits 0 with the model written, 2 for a log that cannot be identified from (no applied torques, too
    short, not exciting a parameter: the line names it)."""
    from ctm.common.setup import robot_of  # the robot model: loaded by identification, not by `ctm`

    started = time.perf_counter()
    try:
        run, samples = log_samples(log)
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
