"""Rich tables of run metrics, one mechanism for `run`, `evaluate` and the reports."""

from __future__ import annotations

from rich.markup import escape
from rich.table import Table

ROWS = (
    ("rms_tracking_error", "RMS tracking error [rad]"),
    ("steady_state_error", "steady-state error [rad]"),
    ("max_tracking_error", "max tracking error [rad]"),
    ("rms_velocity_estimation_error", "RMS velocity-estimation error [rad/s]"),
    ("rms_torque", "RMS torque [N·m]"),
)


def metrics_table(result: dict) -> Table:
    """Per-joint table of one run's metrics."""
    joints = len(result["rms_tracking_error"])
    title = f"{result['scenario']} · {result['method']} · {result['mode']} · {result['steps']} ticks"
    table = Table(title=title)
    table.add_column("metric")
    for j in range(joints):
        table.add_column(f"joint {j + 1}", justify="right")
    for key, label in ROWS:
        values = result.get(key)
        if values is not None:
            table.add_row(escape(label), *(f"{v:.4f}" for v in values))
    return table


def outcome_line(result: dict) -> str:
    """The run's outcome, and why when it is not ok."""
    outcome = result.get("outcome", "?")
    colour = {"ok": "green", "degraded": "yellow"}.get(outcome, "red")
    reason = f": {escape(result['reason'])}" if result.get("reason") else ""
    return f"outcome: [{colour}]{outcome}[/{colour}]{reason}"


def timing_line(result: dict) -> str:
    rtt = result.get("rtt_us")
    line = f"deadline misses: {result.get('deadline_misses', 0)}"
    if rtt:
        line += f"   round trip p50 {rtt['p50']:.0f} µs, p99 {rtt['p99']:.0f} µs, max {rtt['max']:.0f} µs"
    return line
