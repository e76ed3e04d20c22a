"""`ctm evaluate`: a run's metrics from its MCAP alone, with the same keys as `ctm run --json`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import msgspec
import typer
from rich.markup import escape
from rich.table import Table

from ctm.common.metrics import evaluate, mismatch
from ctm.common.result import RunResult, as_dict
from ctm.common.statistics import flatten
from ctm.runtime.log import Log, LogError, read_log
from ctm.runtime.output import console, problems
from ctm.apps.tables import ROWS, show

TIMING = (("gateway.missed", "misses"), ("rtt_us.p50", "RTT p50 [µs]"), ("rtt_us.p99", "RTT p99 [µs]"),
          ("rtt_us.max", "RTT max [µs]"))


def evaluate_log(path: Path, steady_window: float | None = None) -> tuple[RunResult, Log]:
    """The result of the run in `path`, with its log (`warning` when it is truncated and `problems`
    when it is damaged: the metrics are then those of what could be read); LogError when its
    metadata's scenario cannot be the one its messages were made with."""
    log = read_log(path)
    return of_log(log, path, steady_window), log


def of_log(log: Log, path: Path, steady_window: float | None = None) -> RunResult:
    """A read log's result, with where it came from."""
    if why := mismatch(log.trace):
        raise LogError(f"{path}: {why}")
    return msgspec.structs.replace(evaluate(log.trace, steady_window, log.complete), mcap=str(path),
                                   warning=None if log.complete else log.warning, problems=log.problems)


def fmt(value: object) -> str:
    if isinstance(value, float):
        return "—" if math.isnan(value) else f"{value:.4f}"
    return "—" if value is None else str(value)


def whole(value: object) -> str:
    """Microseconds and counts: whole numbers are precise enough."""
    return fmt(round(value) if isinstance(value, float) else value)


TextTable = tuple[str, list[str], list[list[str]]]  # title, header, rows


def metric_tables(results: list[RunResult], labels: list[str]) -> list[TextTable]:
    """One table per metric, as the paper's Tables III and IV: a row per run, a column per joint."""
    joints = max(len(r.rms_tracking_error) for r in results)
    header = ["run", "method", *(f"joint {j + 1}" for j in range(joints))]
    tables = []
    for key, title in ROWS:
        rows = [[label, r.method, *map(fmt, getattr(r, key))] for r, label in zip(results, labels)
                if getattr(r, key) is not None]
        if rows:
            tables.append((title, header, rows))
    if any(r.mode == "realtime" or r.gateway.missed for r in results):
        rows = [[label, r.method, *(whole(flatten(as_dict(r)).get(key)) for key, _ in TIMING)]
                for r, label in zip(results, labels)]
        tables.append(("timing", ["run", "method", *(name for _, name in TIMING)], rows))
    return tables


def rich_table(title: str, header: list[str], rows: list[list[str]]) -> Table:
    table = Table(title=escape(title), min_width=len(title) + 4)  # a title that does not wrap
    for i, name in enumerate(header):
        table.add_column(escape(name), justify="left" if i < 2 else "right")
    for row in rows:
        table.add_row(*map(escape, row))
    return table


def command(
    logs: Annotated[list[Path], typer.Argument(help="MCAP logs written by a run", show_default=False)],
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object per log, one per line")] = False,
    steady_window: Annotated[Optional[float], typer.Option(
        help="steady-state window [s]; default: the scenario's steady_window")] = None,
) -> None:
    """Compute a run's metrics and outcome from its MCAP alone.

    Exits 0 if every run's outcome is ok, 3 if any is degraded, safe-state or aborted, 2 if a file
    is not a ctm log or is damaged (a line per problem on stderr; what was read is still printed).
    A truncated log (its recorder was killed) is evaluated up to its last complete chunk, with a warning."""
    results, failed = [], False
    for path in logs:
        try:
            result, _ = evaluate_log(path, steady_window)
        except LogError as error:
            problems("error", error.lines)
            failed = True
            continue
        problems("warning", [result.warning] if result.warning else [])
        problems("error", result.problems)
        failed = failed or bool(result.problems)
        results.append(result)
    if as_json or len(results) == 1:
        for result in results:
            show(result, as_json)
    elif results:
        labels = [Path(r.mcap).stem + (" (truncated)" if r.warning else "") + (" (damaged)" if r.problems else "")
                  for r in results]
        for table in metric_tables(results, labels):
            console.print(rich_table(*table))
    raise typer.Exit(2 if failed else exit_code(results))


def exit_code(results: list[RunResult]) -> int:
    """0 when every run's outcome is ok, else 3 (the README's table of exit codes)."""
    return 0 if all(r.outcome == "ok" for r in results) else 3
