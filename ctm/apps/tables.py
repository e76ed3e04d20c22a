"""A run's result for a person: the per-joint metrics table, the timing and outcome lines, and
`show`, which `ctm run` and `ctm evaluate` print with; the reports use the same rows."""

from __future__ import annotations

from rich.markup import escape
from rich.table import Table

from ctm.common.result import RunResult, to_json
from ctm.runtime.output import console

ROWS = (
    ("rms_tracking_error", "RMS tracking error [rad]"),
    ("steady_state_error", "steady-state error [rad]"),
    ("max_tracking_error", "max tracking error [rad]"),
    ("rms_velocity_estimation_error", "RMS velocity-estimation error [rad/s]"),
    ("rms_torque", "RMS torque [N·m]"),
)


def metrics_table(result: RunResult) -> Table:
    """Per-joint table of one run's metrics."""
    table = Table(title=f"{result.scenario} · {result.method} · {result.mode} · {result.steps} ticks")
    table.add_column("metric")
    for j in range(len(result.rms_tracking_error)):
        table.add_column(f"joint {j + 1}", justify="right")
    for key, label in ROWS:
        values = getattr(result, key)
        if values is not None:
            table.add_row(escape(label), *(f"{v:.4f}" for v in values))
    return table


def outcome_line(result: RunResult) -> str:
    """The run's outcome, and why when it is not ok."""
    colour = {"ok": "green", "degraded": "yellow"}.get(result.outcome, "red")
    reason = f": {escape(result.reason)}" if result.reason else ""
    return f"outcome: [{colour}]{result.outcome}[/{colour}]{reason}"


def timing_line(result: RunResult) -> str:
    line = f"deadline misses: {result.gateway.missed}"
    if rtt := result.rtt_us:
        line += f"   round trip p50 {rtt.p50:.0f} µs, p99 {rtt.p99:.0f} µs, max {rtt.max:.0f} µs"
    return line


def show(result: RunResult, as_json: bool) -> None:
    """One run's result: its JSON (`--json`, one line), or the table and lines a person reads."""
    if as_json:
        print(to_json(result).decode())
        return
    console.print(metrics_table(result))
    for key, why in result.absent.items():
        console.print(f"{key.replace('_', ' ')}: absent, {why}", highlight=False, soft_wrap=True)
    if result.mode == "realtime" or result.gateway.missed:
        console.print(timing_line(result))
    console.print(outcome_line(result), highlight=False, soft_wrap=True)
    if result.placement:
        console.print("placed: " + ", ".join(f"{service} on {agent}" for service, agent in result.placement.items()),
                      highlight=False, soft_wrap=True)
    if result.mcap:
        console.print(f"log: {result.mcap}", highlight=False, soft_wrap=True)
