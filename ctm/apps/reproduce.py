"""`ctm reproduce paper`: the paper's Tables I, III and IV next to ours, and what the paper left out.

Three built-in campaigns run as one pool: `paper-table1` (2-link), `paper-tables34` (panda6) and
`paper-disturbances` (2-link, every disturbance family × seeds). Each gets its own results.csv,
summary.md and plots; `reproduce.md` sets our figures beside the paper's, with the reductions
both ways, and lists every place where PM does worse than another method.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional, Sequence

import typer

from ctm.common.statistics import group, reduction, spread
from ctm.apps.campaign import (Campaign, RunRecord, SchedulerOption, WorkersOption, execute_all, load_campaign, refuse,
                               where_of, write_results)
from ctm.apps.pool import Workers
from ctm.runtime.log import read_log
from ctm.runtime.output import done
from ctm.apps.report import METRIC_LABELS, markdown_table, plot_traces

TABLE_ORDER = ("PM", "OB", "CV", "FD", "CDL")  # the methods in the order of the paper's tables
OK = ("done", "reused")

# The paper's figures (see the paper notes beside it), per method and joint.
PAPER_TABLE_I = {"PM": [0.1364, 0.1466], "OB": [0.2221, 0.3452]}
PAPER_TABLE_III = {
    "PM": [0.0068, 0.0033, 0.0123, 0.0091, 0.0155, 0.0103],
    "CV": [0.0184, 0.0038, 0.0261, 0.0220, 0.0489, 0.0444],
    "OB": [0.0694, 0.0148, 0.0831, 0.0681, 0.1268, 0.1256],
}
PAPER_TABLE_IV = {
    "PM": [0.0080, 0.0009, 0.0077, 0.0003, 0.0062, 0.0004],
    "CV": [0.0326, 0.0038, 0.0436, 0.0244, 0.0648, 0.0531],
    "OB": [0.1181, 0.0136, 0.1448, 0.0773, 0.1671, 0.1511],
}


@dataclass(frozen=True)
class PaperTable:
    title: str
    campaign: str
    metric: str
    paper: dict[str, list[float]]


TABLES = (
    PaperTable("Table I — paper-2link, RMS velocity-estimation error [rad/s]", "paper-table1",
               "rms_velocity_estimation_error", PAPER_TABLE_I),
    PaperTable("Table III — paper-panda6, RMS tracking error [rad]", "paper-tables34", "rms_tracking_error",
               PAPER_TABLE_III),
    PaperTable("Table IV — paper-panda6, steady-state tracking error [rad]", "paper-tables34", "steady_state_error",
               PAPER_TABLE_IV),
)
FAMILY_METRICS = ("rms_velocity_estimation_error", "rms_tracking_error", "steady_state_error")


# A method beats PM only by more than this, relatively and absolutely: closer than that is a tie
# (CDL is tuned to track exactly like PM; errors of 1e-5 rad are quantisation).
TIE_RELATIVE, TIE_ABSOLUTE = 0.05, 1e-4


def beats(theirs: float, pm: float) -> bool:
    return pm - theirs > max(TIE_RELATIVE * theirs, TIE_ABSOLUTE)


@dataclass(frozen=True)
class Loss:
    """A place (study, metric, joint) where other methods have a clearly smaller error than PM."""

    where: str
    metric: str
    joint: int
    pm: float
    better: dict[str, float]

    def line(self) -> str:
        others = ", ".join(f"{m} {v:.4f}" for m, v in self.better.items())
        return f"- {self.where}, {METRIC_LABELS[self.metric]}, joint {self.joint}: PM {self.pm:.4f}; better: {others}"


def losses_at(where: str, metric: str, joint: int, pm: float, others: dict[str, float]) -> list[Loss]:
    better = {m: v for m, v in others.items() if m != "PM" and beats(v, pm)}
    return [Loss(where, metric, joint, pm, better)] if better else []


def percent(value: float, loss: bool) -> str:
    """A reduction in percent; in bold where PM clearly loses (see `beats`), so that it cannot be missed."""
    if math.isnan(value):
        return "—"
    return f"**{value:+.0f} %**" if loss else f"{value:+.0f} %"


def by_method(outcomes: Sequence[RunRecord], metric: str) -> dict[str, list[float]]:
    return {o.run.scenario.control.method: getattr(o.result, metric) for o in outcomes
            if o.status in OK and getattr(o.result, metric) is not None}


def paper_table(table: PaperTable, outcomes: Sequence[RunRecord]) -> tuple[str, list[Loss]]:
    """Rows per method (paper, ours), then PM's reduction against each of the paper's other methods,
    both ways: 1 − PM/other (the paper's reading) and other/PM − 1."""
    ours = by_method(outcomes, table.metric)
    joints = len(next(iter(table.paper.values())))
    header = ["", *(f"joint {j + 1}" for j in range(joints))]
    rows, losses = [], []
    for method in TABLE_ORDER:
        if method in table.paper:
            rows.append([f"{method}, paper", *(f"{v:.4f}" for v in table.paper[method])])
        if method in ours:
            rows.append([f"{method}, ours", *(f"{v:.4f}" for v in ours[method])])
    for other in (m for m in table.paper if m != "PM"):
        for source, figures in (("paper", table.paper), ("ours", ours)):
            if "PM" in figures and other in figures:
                pm, theirs = figures["PM"], figures[other]
                # Negative either way means PM is worse; bold where it is more than a tie.
                rows.append([f"PM below {other}, {source}",
                             *(percent(reduction(p, o), beats(o, p)) for p, o in zip(pm, theirs))])
                rows.append([f"{other} above PM, {source}",
                             *(percent(-reduction(o, p), beats(o, p)) for p, o in zip(pm, theirs))])
    for j, pm in enumerate(ours.get("PM", [])):
        losses += losses_at(table.title.split(" — ")[0], table.metric, j + 1, pm, {m: v[j] for m, v in ours.items()})
    return f"### {table.title}\n\n{markdown_table(header, rows)}", losses


def family_tables(outcomes: Sequence[RunRecord]) -> tuple[str, list[Loss]]:
    """Per metric: a row per disturbance family and joint, a column per method (mean ± std over
    the seeds), PM's reduction against OB, and the methods that beat PM there."""
    runs = [{"kind": o.run.scenario.disturbance.kind, "method": o.run.scenario.control.method,
             "seed": o.run.values.get("seed"), "result": o.result} for o in outcomes if o.status in OK]
    methods = [m for m in TABLE_ORDER if any(r["method"] == m for r in runs)]
    seeds = len({r["seed"] for r in runs})
    text, losses = [], []
    for metric in FAMILY_METRICS:
        rows = []
        for (kind,), members in group(runs, ["kind"]):
            cells = {method: [getattr(r["result"], metric) for r in rs] for (method,), rs in group(members, ["method"])}
            for j in range(len(cells["PM"][0])):
                stats = {m: spread(values[j] for values in cells.get(m, [])) for m in methods}
                pm = stats["PM"].mean
                found = losses_at(f"{kind} disturbance", metric, j + 1, pm, {m: st.mean for m, st in stats.items()})
                losses += found
                beaten = ", ".join(f"**{m}**" for loss in found for m in loss.better) or "—"
                rows.append([kind, str(j + 1), *(str(stats[m]) for m in methods),
                             percent(reduction(pm, stats["OB"].mean), beats(stats["OB"].mean, pm)), beaten])
        header = ["disturbance", "joint", *methods, "PM below OB", "beat PM"]
        text.append(f"### {METRIC_LABELS[metric]}, mean ± std over {seeds} seeds\n\n{markdown_table(header, rows)}")
    return "\n".join(text), losses


def figures(campaigns: dict[str, list[RunRecord]], out: Path) -> list[Path]:
    """Fig. 4 (2-link: PM and OB) and Fig. 7 (panda6: PM, CV, OB) in the paper's style."""
    written = []
    for prefix, name, methods in (("fig4-", "paper-table1", ("PM", "OB")), ("fig7-", "paper-tables34", ("PM", "CV", "OB"))):
        chosen = [o for m in methods for o in campaigns[name] if o.status in OK and o.run.scenario.control.method == m]
        if chosen:
            traces = [read_log(Path(o.result.mcap)).trace for o in chosen]
            written += plot_traces(traces, [o.run.scenario.control.method for o in chosen], out, prefix)
    return written


def write_reproduction(campaigns: dict[str, Campaign], outcomes: dict[str, list[RunRecord]], out: Path,
                       seconds: float, where: Workers) -> Path:
    sections, losses = [], []
    for table in TABLES:
        text, found = paper_table(table, outcomes[table.campaign])
        sections.append(text)
        losses += found
    family_text, found = family_tables(outcomes["paper-disturbances"])
    losses += found
    failed = [o for runs in outcomes.values() for o in runs if o.status not in OK]
    unique = {o.run.run_id: o for runs in outcomes.values() for o in runs}
    total, reused = len(unique), sum(o.status == "reused" for o in unique.values())
    lines = [
        "# Reproduction of Park & Kim, Tables I, III and IV\n",
        f"{total} runs ({reused} of them reused from an earlier run; {where}) in "
        f"{seconds:.0f} s. Reductions are 1 − PM/other in percent (the paper's reading: Table I's 38 % and "
        "57 %) and, the other way, other/PM − 1; a negative figure (bold) is a place where PM does worse. "
        f"\"Better\" below means smaller by more than {TIE_RELATIVE:.0%} and {TIE_ABSOLUTE:g}; closer is a tie.\n",
        "## The paper's tables\n", *sections,
        "Figures in the paper's style: " + ", ".join(f"[{f.stem}]({f.name})" for f in figures(outcomes, out)) + ".\n",
        "## What the paper left out: disturbance families and seeds\n",
        campaigns["paper-disturbances"].description + "\n", family_text,
        "Plots and per-cell tables: [paper-disturbances/summary.md](paper-disturbances/summary.md).\n",
        f"## Workers PM loses ({len(losses)})\n", *(loss.line() for loss in losses), "",
    ]
    if failed:
        lines += ["## Runs that failed\n", *(f"- {o.run.run_id}: {o.status} {o.error}" for o in failed), ""]
    path = out / "reproduce.md"
    path.write_text("\n".join(lines))
    return path


def reproduce(out: Path, seeds: int | None, where: Workers) -> tuple[Path, list[RunRecord]]:
    """Run the three studies in one pool (shared runs once) and write every result under `out`."""
    start = time.monotonic()
    campaigns = {name: load_campaign(name, seeds=seeds if name == "paper-disturbances" else None)
                 for name in ("paper-table1", "paper-tables34", "paper-disturbances")}
    every = [run for c in campaigns.values() for run in c.runs]
    done = {o.run.run_id: o for o in execute_all(every, out / "runs", where)}
    outcomes = {name: [done[run.run_id] for run in c.runs] for name, c in campaigns.items()}
    for name, campaign in campaigns.items():
        write_results(campaign, outcomes[name], out / name)
    path = write_reproduction(campaigns, outcomes, out, time.monotonic() - start, where)
    return path, list(done.values())


def command(
    study: Annotated[str, typer.Argument(help="what to reproduce: paper")] = "paper",
    out: Annotated[Path, typer.Option(help="directory for the runs and the report")] = Path("reproduce"),
    seeds: Annotated[Optional[int], typer.Option(help="seeds per cell of the disturbance study [default: 2]")] = None,
    workers: WorkersOption = None,
    inproc: Annotated[bool, typer.Option("--inproc", help="plant and controller in one process, no Zenoh")] = False,
    scheduler: SchedulerOption = None,
) -> None:
    """Run the paper's studies and write reproduce.md with our tables next to the paper's."""
    from ctm.apps.cluster import ClusterError

    if study != "paper":
        refuse(f"unknown study {study!r}: the only one is 'paper'")
    try:
        path, outcomes = reproduce(out, seeds, where_of("inproc" if inproc else "zenoh", workers, scheduler))
    except ClusterError as error:
        refuse(str(error))
    failed = sum(o.status not in OK for o in outcomes)
    done(f"wrote {path} ({len(outcomes)} runs, {failed} failed)")
    raise typer.Exit(1 if failed else 0)
