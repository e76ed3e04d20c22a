"""`ctm report`: figures in the style of the paper's Figs. 4 and 7, and a markdown report.

One figure per quantity (tracking error, velocity-estimation error, torque, u_ψ), one subplot per
joint, the runs overlaid and labelled by method (and by whatever else differs between them).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Callable, Sequence

import numpy as np
import typer

from ctm.common.scenario import to_dict
from ctm.common.statistics import differing, group, joint_column, spread
from ctm.common.trace import Trace
from ctm.common.result import RunResult
from ctm.runtime.output import console, problems
from ctm.apps.evaluate import evaluate_log, metric_tables
from ctm.runtime.log import LogError
from ctm.apps.tables import ROWS

if TYPE_CHECKING:
    import matplotlib.pyplot as plt


@dataclass(frozen=True)
class Quantity:
    name: str  # file stem
    title: str
    ylabel: str  # symbol and unit
    of: Callable[[Trace], np.ndarray | None]


QUANTITIES = (
    Quantity("tracking_error", r"tracking error $e = q_d - q$", r"$e$ [rad]", lambda tr: tr.q_d - tr.q),
    Quantity("velocity_error", r"velocity-estimation error $\tilde v = \dot q - \hat v$", r"$\tilde v$ [rad/s]",
             lambda tr: None if tr.dq is None else tr.dq - tr.dq_hat),
    Quantity("torque", r"commanded torque $\tau$", r"$\tau$ [N·m]", lambda tr: tr.tau),
    Quantity("u_psi", r"robust signal $u_\psi$", r"$u_\psi$ [rad/s²]", lambda tr: tr.u_psi),
)
METRIC_LABELS = dict(ROWS)


def labels_for(traces: Sequence[Trace], names: Sequence[str]) -> list[str]:
    """Legend entries: the method, then every other scenario field that tells the runs apart."""
    tables = [to_dict(tr.scenario) for tr in traces]
    fields = differing(tables, ignore=("control.method", "description"))
    # disturbance.seed and sensors.seed usually move together: "seed=1" once, not twice.
    labels = [", ".join(dict.fromkeys(value_label(p, lookup(table, p)) for p in ["control.method", *fields]))
              for table in tables]
    # Identical scenarios (the same run twice) are told apart by file name.
    return [f"{lab} ({name})" if labels.count(lab) > 1 else lab for lab, name in zip(labels, names)]


def value_label(path: str, value: object) -> str:
    """A grid value in a legend: the method bare ("PM"), any other field as `leaf=value`."""
    return str(value) if path == "control.method" else f"{path.rsplit('.', 1)[-1]}={value}"


def lookup(table: dict, path: str) -> object:
    for part in path.split("."):
        table = table.get(part) if isinstance(table, dict) else None
    return table


def pyplot():
    """matplotlib.pyplot on the file-only backend, imported on first use so that `ctm` starts fast."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on a server or in CI
    import matplotlib.pyplot as plt

    return plt


def subplot_grid(joints: int, title: str, xlabel: str, ylabel: str) -> tuple[plt.Figure, list[plt.Axes]]:
    """One subplot per joint: a column up to three joints (Fig. 4), two columns beyond (Fig. 7)."""
    plt = pyplot()
    cols = 1 if joints <= 3 else 2
    rows = math.ceil(joints / cols)
    fig, grid = plt.subplots(rows, cols, figsize=(7.0 if cols == 1 else 11.0, 2.3 * rows + 0.9), sharex=True,
                             squeeze=False)
    axes = list(grid.flat)
    for extra in axes[joints:]:
        extra.set_visible(False)
    for j, ax in enumerate(axes[:joints]):
        ax.set_title(f"joint {j + 1}", fontsize=9, loc="left")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    for ax in axes[max(0, joints - cols):joints]:
        ax.set_xlabel(xlabel)
        ax.xaxis.set_tick_params(labelbottom=True)
    fig.suptitle(title)
    return fig, axes[:joints]


def save(fig: plt.Figure, axes: list[plt.Axes], path: Path) -> Path:
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=min(len(names), 5), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.04 + 0.025 * math.ceil(len(names) / 5), 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    pyplot().close(fig)
    return path


def plot_traces(traces: Sequence[Trace], labels: Sequence[str], out: Path, prefix: str = "") -> list[Path]:
    """One PNG per quantity that the runs have, the runs overlaid in each joint's subplot."""
    joints = max(tr.q.shape[1] for tr in traces)
    written = []
    for quantity in QUANTITIES:
        series = [(quantity.of(tr), tr.t, label) for tr, label in zip(traces, labels)]
        series = [s for s in series if s[0] is not None]
        if not series:
            continue
        fig, axes = subplot_grid(joints, quantity.title, "time [s]", quantity.ylabel)
        for values, t, label in series:
            for j, ax in enumerate(axes[:values.shape[1]]):
                ax.plot(t, values[:, j], linewidth=0.9, label=label)
        written.append(save(fig, axes, out / f"{prefix}{quantity.name}.png"))
    return written


def plot_metric(rows: Sequence[dict], metric: str, x: str, series: Sequence[str], path: Path,
                title: str = "") -> Path:
    """Mean ± std over repetitions of a per-joint metric against grid axis `x`, a line per series cell.

    `rows` are flat results (`ctm.common.statistics.flatten`) that also hold the grid values."""
    joints = sum(1 for key in rows[0] if key.startswith(f"{metric}.j")) if rows else 0
    if joints == 0:
        raise ValueError(f"no run has the metric {metric!r}")
    xs = [value for (value,), _ in group(rows, [x])]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xs)
    positions = xs if numeric else list(range(len(xs)))
    cells = group(rows, series)
    label = METRIC_LABELS.get(metric, metric)
    unit = label[label.rfind("["):] if "[" in label else label  # the title names the metric
    fig, axes = subplot_grid(joints, title or f"{label} against {x}", x, unit)
    width = 0.0 if numeric else 0.6 / max(len(cells), 1)  # side by side at a category
    for i, (cell, members) in enumerate(cells):
        by_x = {repr(value): at for (value,), at in group(members, [x])}
        label = ", ".join(value_label(p, v) for p, v in zip(series, cell)) or "all runs"
        for j, ax in enumerate(axes):
            points = [(pos, spread(r.get(joint_column(metric, j)) for r in by_x[repr(value)]))
                      for pos, value in zip(positions, xs) if repr(value) in by_x]
            shift = (i - (len(cells) - 1) / 2) * width
            # Categories have no order: markers only; a numeric axis gets its lines.
            ax.errorbar([p + shift for p, _ in points], [s.mean for _, s in points], yerr=[s.std for _, s in points],
                        marker="o", markersize=4, capsize=3, linewidth=1, linestyle="-" if numeric else "none",
                        label=label)
    if not numeric:
        for ax in axes:
            ax.set_xticks(positions, [str(v) for v in xs])
            ax.set_xlim(-0.5, len(xs) - 0.5)
    return save(fig, axes, path)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub-flavoured markdown table; numbers are right-aligned."""
    def cell(value: object) -> str:
        return str(value).replace("|", "\\|")

    numeric = [all(_is_number(row[i]) for row in rows) for i in range(len(header))]
    align = ["---:" if right else "---" for right in numeric]
    lines = [header, align, *rows]
    return "\n".join("| " + " | ".join(map(cell, line)) + " |" for line in lines) + "\n"


NUMBER = re.compile(r"\**[+\-−]?[\d.]+(e[+-]?\d+)?( ± [\d.]+)?( %)?\**|—|")


def _is_number(value: object) -> bool:
    """Figures as the tables print them: 0.1234, 0.1 ± 0.02, **−12 %**, or — for none."""
    return NUMBER.fullmatch(str(value)) is not None


def metrics_markdown(results: Sequence[RunResult], labels: Sequence[str]) -> str:
    return "\n".join(f"**{title}**\n\n{markdown_table(header, rows)}"
                     for title, header, rows in metric_tables(list(results), list(labels)))


def log_paths(sources: Sequence[Path]) -> list[Path]:
    """The MCAPs named, with every *.mcap below a directory, in name order."""
    paths: list[Path] = []
    for source in sources:
        paths += sorted(source.rglob("*.mcap")) if source.is_dir() else [source]
    return paths


def write_report(sources: Sequence[Path], out: Path,
                 steady_window: float | None = None) -> tuple[Path | None, list[str], list[str]]:
    """Figures and report.md for the logs in `sources`, from what each could be read of.

    Returns the report (None: no log was readable), then the warnings (truncated logs) and the
    errors (files that are not ctm logs, damage), one line each."""
    results, traces, names, warnings, errors = [], [], [], [], []
    for path in log_paths(sources):
        try:
            result, log = evaluate_log(path, steady_window)
        except LogError as err:
            errors += err.lines
            continue
        warnings += [result.warning] if result.warning else []
        errors += result.problems
        results.append(result)
        traces.append(log.trace)
        names.append(path.stem)
    if not traces:
        return None, warnings, errors + ["no readable ctm log among " + ", ".join(map(str, sources))]
    labels = labels_for(traces, names)
    figures = plot_traces(traces, labels, out)
    lines = [f"# Report: {', '.join(sorted({r.scenario for r in results}))}\n",
             "| run | label | log |", "|---|---|---|",
             *(f"| {n} | {lab} | `{r.mcap}` |" for n, lab, r in zip(names, labels, results)), "",
             metrics_markdown(results, labels), "## Figures\n",
             *(f"![{f.stem}]({f.name})\n" for f in figures)]
    if warnings or errors:
        lines += ["## Problems\n", *(f"- {p}" for p in errors + warnings)]
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report, warnings, errors


def command(
    sources: Annotated[list[Path], typer.Argument(help="MCAP logs, or directories holding them", show_default=False)],
    out: Annotated[Path, typer.Option(help="directory for the PNGs and report.md")] = Path("report"),
    steady_window: Annotated[float | None, typer.Option(help="steady-state window [s]")] = None,
) -> None:
    """Plot runs per joint (overlaid) and write report.md with their metric tables.

    Exits 2 if a file is not a ctm log or is damaged, a line per problem on stderr; what was read is still reported.

    A truncated log (its recorder was killed) is shown up to its last complete chunk, with a warning."""
    report, warnings, errors = write_report(sources, out, steady_window)
    problems("warning", warnings)
    problems("error", errors)
    if report:
        console.print(f"wrote {report} and its figures", highlight=False)
    raise typer.Exit(2 if errors else 0)
