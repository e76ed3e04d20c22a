"""`ctm replay`: another method's estimator driven open loop through a recorded run's measured positions
and applied torques, its velocity estimate scored against the log's truth (a simulator's) or, where there
is none (a hardware log), against the zero-phase derivative of the measured positions."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer
from rich.console import Console

from ctm.common.metrics import rms
from ctm.common.scenario import ScenarioError, apply_override, from_dict, resolve_model, to_dict
from ctm.runtime.log import LogError, read_log

NOT_CLAIMED = ("not claimed: closed-loop behaviour cannot be replayed (the arm moved as {method} made it move, "
               "not as {replayed} would have)")
TRACKING = ("rms_tracking_error", "steady_state_error", "max_tracking_error", "rms_torque")


def replay_log(path: Path, method: str, overrides: list[str]) -> dict:
    """The replayed method's metrics, with the keys of `ctm evaluate` that replay can know."""
    from ctm.common.identification import zero_phase_velocity
    from ctm.common.replay import replay

    log = read_log(path)
    recorded = log.trace.scenario
    table = to_dict(recorded)
    for assignment in [f"control.method={method}", *overrides]:
        apply_override(table, assignment)
    resolve_model(table, "--set")
    scenario = from_dict(table, f"{path} with --method {method}")
    replayed = replay(scenario, log.states)
    trace = log.trace
    if trace.dq is not None:
        reference, against = trace.dq, "truth (the simulator's q̇)"
    else:
        reference, against = zero_phase_velocity(trace.q_measured, scenario.period), \
            "zero-phase derivative of the measured positions (the log has no truth)"
    words = {"method": recorded.control.method, "replayed": method}
    return {
        "scenario": scenario.name, "method": method, "mode": "replay", "steps": int(trace.ticks),
        "rms_velocity_estimation_error": rms(reference - replayed.dq_hat),
        "velocity_reference": against,
        "replayed": {"log": str(path), "recorded_method": recorded.control.method},
        "absent": {key: NOT_CLAIMED.format(**words) for key in TRACKING},
    }


def command(
    log: Annotated[Path, typer.Argument(help="MCAP log of a run", show_default=False)],
    method: Annotated[str, typer.Option(help="the method whose estimator to drive: CV, FD, OB, CDL or PM")],
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="FIELD=VALUE override (gains …), repeatable")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON object")] = False,
) -> None:
    """Drive METHOD's estimator open loop through the run's measured positions and applied torques and
    score its velocity estimate. Tracking figures are not claimed: closed-loop behaviour cannot be replayed.

    Exits 0, or 2 for invalid input (a log that cannot be read, a method that needs what the log lacks)."""
    try:
        result = replay_log(log, method, list(set_ or []))
    except (LogError, ScenarioError, ValueError) as err:
        Console(stderr=True, soft_wrap=True).print(f"[red]error:[/red] {log}: {err}", highlight=False)
        raise typer.Exit(2)
    if as_json:
        print(json.dumps(result))
        return
    console = Console()
    console.print(f"{result['scenario']} · {method} replayed on a {result['replayed']['recorded_method']} run · "
                  f"{result['steps']} ticks", highlight=False)
    console.print("RMS velocity-estimation error \\[rad/s]: "
                  + "  ".join(f"{v:.4f}" for v in np.asarray(result["rms_velocity_estimation_error"])), highlight=False)
    console.print(f"against the {result['velocity_reference']}", highlight=False)
    console.print("tracking figures: " + result["absent"]["rms_tracking_error"], highlight=False, soft_wrap=True)
