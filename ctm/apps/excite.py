"""`ctm excite`: a scenario whose reference excites the arm for identification (a finite Fourier series
per joint, designed for a well-conditioned regressor), to run with `ctm run` and identify with `ctm identify`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer
from rich.console import Console

from ctm.common.scenario import ScenarioError, from_dict, load_scenario, load_table


def command(
    scenario: Annotated[str, typer.Argument(help="the scenario to excite (its robot, plant, sensors, gains)")] = "paper-panda6",
    out: Annotated[Path, typer.Option(help="the scenario file to write (TOML)")] = Path("excite.toml"),
    period: Annotated[float, typer.Option(help="the series' period [s]")] = 10.0,
    periods: Annotated[int, typer.Option(min=1, help="periods the run lasts")] = 1,
    harmonics: Annotated[int, typer.Option(min=2, help="harmonics per joint")] = 5,
    amplitude: Annotated[float, typer.Option(help="largest excursion from the start per joint [rad]")] = 0.8,
    velocity_share: Annotated[float, typer.Option(help="share of the velocity limits used")] = 0.5,
    torque_share: Annotated[float, typer.Option(help="share of the torque limits the nominal model may use")] = 0.6,
    seed: Annotated[int, typer.Option(min=0, help="seed of the random starts")] = 0,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="FIELD=VALUE override, repeatable")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON object")] = False,
) -> None:
    """Design an excitation for the scenario's robot about its initial pose and write the scenario that runs it.

    Exits 0 with the file written, 2 for invalid input."""
    from ctm.common.excitation import design
    from ctm.common.setup import initial_q, robot_of, validate

    err = Console(stderr=True, soft_wrap=True)
    for name, value in (("--period", period), ("--amplitude", amplitude), ("--velocity-share", velocity_share),
                        ("--torque-share", torque_share)):
        if not (np.isfinite(value) and value > 0):
            err.print(f"[red]error:[/red] {name} must be a finite number > 0, got {value:g}", highlight=False)
            raise typer.Exit(2)
    try:
        _, table = load_table(scenario, set_ or [])
        base = load_scenario(scenario, set_ or [])
        robot = robot_of(base)
        found = design(robot, initial_q(base, robot), period, harmonics, amplitude, velocity_share, torque_share, seed)
        table = table | {"name": f"{base.name}-excite", "duration": period * periods,
                         "description": f"excitation of {base.robot} for `ctm identify`: {harmonics} harmonics of "
                                        f"{period:g} s, condition number {found.condition:.1f}",
                         # the base's own reference kept beside: trajectory.kind switches back to it
                         "trajectory": table.get("trajectory", {}) | {
                             "kind": "fourier", "start": "initial", "period": period,
                             "sine": found.series.sine.tolist(), "cosine": found.series.cosine.tolist()}}
        validate(from_dict(table, str(out)))
    except (ScenarioError, ValueError) as error:
        err.print(f"[red]error:[/red] {error}", highlight=False)
        raise typer.Exit(2)
    import msgspec.toml  # tomli-w: only where a scenario is written

    out.write_bytes(msgspec.toml.encode(table))
    result = {"scenario": str(out), "condition": found.condition, "peak_velocity": found.peak_velocity.tolist(),
              "peak_torque": found.peak_torque.tolist()}
    if as_json:
        print(json.dumps(result))
        return
    Console().print(f"wrote {out}: {robot.dof} joints, {harmonics} harmonics of {period:g} s, condition number "
                    f"{found.condition:.1f} (column-normalised base regressor); peak velocity "
                    + " ".join(f"{v:.2f}" for v in found.peak_velocity) + " rad/s, peak torque (nominal) "
                    + " ".join(f"{v:.1f}" for v in found.peak_torque) + " N·m", highlight=False)
