"""`ctm campaign`: a grid over scenario fields times seeds, run in parallel, resumable.

A campaign file (TOML):

    base = "paper-2link"                 # a built-in scenario, or a TOML path beside this file
    description = "…"
    seeds = [0, 1, 2, 3]                 # or a count; each goes to disturbance.seed and sensors.seed
    [set]                                # fixed overrides of the base, as `ctm run --set`
    "disturbance.start" = 3.0
    [grid]                               # dotted scenario paths → the values to run
    "control.method" = ["OB", "PM"]
    "disturbance.kind" = ["none", "constant", "step", "sinusoids", "noise"]
    [[plot]]                             # a metric against a grid axis, a line per `series` cell
    metric = "rms_velocity_estimation_error"
    x = "disturbance.kind"
    series = ["control.method"]          # default: every other grid axis

Each run is named by its grid values and a hash of its whole scenario, so rerunning the same
command finds the runs that are done (their MCAP is complete) and runs only the rest.
"""

from __future__ import annotations

import csv
import hashlib
import importlib.resources
import itertools
import json
import math
import re
import signal
import tomllib
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, NoReturn, Optional, Sequence

import msgspec
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from ctm.common.scenario import Scenario, ScenarioError, load_scenario, to_json
from ctm.common.statistics import dotted, flatten, group, joint_column, spread
from ctm.common.result import RunResult, as_dict
from ctm.runtime.output import done, err_console, fail
from ctm.apps.evaluate import evaluate_log
from ctm.apps.pool import Local, Pool, Run, Workers, mcap_path, one_line
from ctm.runtime.log import LogError
from ctm.apps.tables import ROWS

PER_JOINT_METRICS = tuple(key for key, _ in ROWS)


class CampaignError(ValueError):
    """A campaign file that cannot be run, naming the field that is wrong."""


class Plot(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, frozen=True):
    metric: str
    x: str
    series: list[str] | None = None


class CampaignFile(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, frozen=True):
    base: str
    description: str = ""
    seeds: int | list[int] | None = None
    set: dict[str, object] = {}
    grid: dict[str, object] = {}
    plot: list[Plot] = []


@dataclass(frozen=True)
class Campaign:
    name: str
    description: str
    source: str
    axes: dict[str, list]  # grid path → values, in file order
    seeded: bool
    plots: tuple[Plot, ...]
    runs: tuple[Run, ...]

    @property
    def columns(self) -> list[str]:
        return [*self.axes, *(["seed"] if self.seeded else [])]


# ---------------------------------------------------------------------------------------- plan

def builtin_campaigns() -> list[str]:
    files = importlib.resources.files("ctm.scenarios").joinpath("campaigns")
    return sorted(p.name.removesuffix(".toml") for p in files.iterdir() if p.name.endswith(".toml"))


def read_campaign_text(source: str) -> tuple[str, str, Path | None]:
    """(name, TOML text, directory for relative paths) of a campaign file or a built-in one."""
    path = Path(source)
    if path.is_file():
        return path.stem, path.read_text(), path.parent
    if source in builtin_campaigns():
        return source, importlib.resources.files("ctm.scenarios").joinpath(f"campaigns/{source}.toml").read_text(), None
    raise CampaignError(f"{source}: no such campaign file (built-ins: {', '.join(builtin_campaigns())})")


def assignment(path: str, value: object) -> str:
    """`path=value` as `ctm run --set` reads it: JSON literals are valid TOML values."""
    return f"{path}={json.dumps(value)}"


def run_id_of(values: dict[str, object], scenario: Scenario) -> str:
    """Readable grid values, then a hash of the whole scenario: an edited campaign gets new runs."""
    # A Zenoh key chunk allows letters, digits, "_", "." and "-": lists become 1.0-0.25.
    slug = "_".join(re.sub(r"[^A-Za-z0-9.-]+", "", str(v).replace(", ", "-")) for v in values.values())
    digest = hashlib.sha1(to_json(scenario)).hexdigest()[:8]
    return f"{slug[:60] or 'run'}-{digest}"


def seed_list(seeds: int | list[int] | None) -> list[int] | None:
    if isinstance(seeds, int):
        if seeds < 1:
            raise CampaignError(f"seeds: expected a count ≥ 1 or a list of seeds, got {seeds}")
        return list(range(seeds))
    if seeds is not None and not seeds:
        raise CampaignError("seeds: the list is empty")
    return seeds


MAX_RUNS = 10_000
PLAN_S = 1.2e-3  # building and checking one run's scenario, measured on a 2-core machine


def load_campaign(source: str, seeds: int | list[int] | None = None) -> Campaign:
    """Parse and check a campaign; `seeds` replaces the file's seeds. Every run's scenario is built
    here, so a bad path or value fails before anything runs, naming the field."""
    name, text, folder = read_campaign_text(source)
    try:
        spec = msgspec.convert(tomllib.loads(text), CampaignFile)
    except (tomllib.TOMLDecodeError, msgspec.ValidationError) as err:
        raise CampaignError(f"{source}: {err}") from None
    base = str(folder / spec.base) if folder is not None and spec.base.endswith(".toml") else spec.base
    axes = dotted(spec.grid)
    for path, values in axes.items():
        if not isinstance(values, list) or not values:
            raise CampaignError(f"{source}: grid.{path}: expected a non-empty list of values, got {values!r}")
    fixed = [assignment(p, v) for p, v in dotted(spec.set).items()]
    chosen = seed_list(spec.seeds if seeds is None else seeds)
    campaign_axes = {**axes, **({"seed": chosen} if chosen else {})}
    for plot in spec.plot:
        check_plot(plot, axes, source)
    count = math.prod(len(values) for values in campaign_axes.values())
    if count > MAX_RUNS:
        raise CampaignError(f"{source}: the grid times the seeds is {count} runs, more than a campaign plans "
                            f"({MAX_RUNS}; planning alone takes ~{count * PLAN_S:.0f} s): split it into campaigns")
    runs = tuple(plan_run(base, fixed, dict(zip(campaign_axes, combo)), source)
                 for combo in itertools.product(*campaign_axes.values()))
    return Campaign(name, spec.description, source, axes, bool(chosen), tuple(spec.plot), runs)


def plan_run(base: str, fixed: list[str], values: dict[str, object], source: str) -> Run:
    sets = [assignment(p, v) for p, v in values.items() if p != "seed"]
    if "seed" in values:
        sets += [assignment("disturbance.seed", values["seed"]), assignment("sensors.seed", values["seed"])]
    overrides = (*fixed, *sets)
    try:
        scenario = load_scenario(base, overrides)
    except ScenarioError as err:
        where = ", ".join(f"grid.{p} = {v!r}" for p, v in values.items() if p != "seed") or "set"
        raise CampaignError(f"{source}: {where}: {err}") from None
    return Run(run_id_of(values, scenario), values, overrides, scenario)


def check_plot(plot: Plot, axes: dict[str, list], source: str) -> None:
    if plot.metric not in PER_JOINT_METRICS:
        raise CampaignError(f"{source}: plot.metric: {plot.metric!r} is not one of {', '.join(PER_JOINT_METRICS)}")
    for key, paths in (("x", [plot.x]), ("series", plot.series or [])):
        for path in paths:
            if path not in axes:
                raise CampaignError(f"{source}: plot.{key}: {path!r} is not a grid axis ({', '.join(axes)})")


# ------------------------------------------------------------------------------------- execute

@dataclass
class RunRecord:
    run: Run
    status: str  # "done", "reused", "failed" or "not run"
    result: RunResult | None = None
    error: str = ""
    seconds: float = 0.0


def reuse(run: Run, out_dir: Path, console: Console) -> RunRecord | None:
    """The outcome of a run whose MCAP is already complete and whole, evaluated from that MCAP.

    Any other MCAP is run again. A damaged one (not cut off but not read whole either) is first set
    aside, with one warning line: the run makes its data again, and the file stays for whoever wants
    to know what broke it."""
    path = mcap_path(out_dir, run.run_id)
    if not path.is_file():
        return None
    try:
        result, log = evaluate_log(path)
    except LogError as err:
        damage = err.damage
    else:
        if log.complete and not log.problems and result.outcome != "aborted":  # cut short or aborted: again
            return RunRecord(run, "reused", result)
        damage = log.problems
    if damage:
        aside = set_aside(path)
        more = f" (and {len(damage) - 1} more problems)" if len(damage) > 1 else ""
        console.print(f"[yellow]warning:[/yellow] {escape(damage[0])}{more}; kept as {escape(aside.name)}, running "
                      f"{run.run_id} again", highlight=False, soft_wrap=True)
    return None


def set_aside(path: Path) -> Path:
    """`x.mcap` renamed `x.mcap.damaged`: out of the way of the run and of every `*.mcap` (ctm report)."""
    aside = path.with_name(path.name + ".damaged")
    path.replace(aside)
    return aside


def progress_bar(console: Console) -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("running {task.fields[running]} · failed {task.fields[failed]}"),
                    TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(), console=console)




def where_of(backend: str, workers: int | None, scheduler: str | None) -> Workers:
    """This machine's process pool, or the Dask cluster behind `scheduler`."""
    if scheduler is None:
        return Local(backend, workers)
    from ctm.apps.cluster import Cluster

    return Cluster(scheduler, backend, workers)


def execute_all(runs: Sequence[Run], out_dir: Path, where: Workers, console: Console | None = None) -> list[RunRecord]:
    """Every run not yet complete in `out_dir`, as many at a time as `where` takes; outcomes in the
    order of `runs`.

    On Ctrl-C (or SIGTERM) no further run starts, the running ones end, and the outcomes so far
    are returned with the rest "not run", so that the caller still writes what is done."""
    unique = list({run.run_id: run for run in runs}.values())  # studies may share a run
    outcomes: dict[str, RunRecord] = {}
    with where.open(out_dir) as pool, progress_bar(console or err_console) as bar:
        checking = bar.add_task("checking existing logs", total=len(unique), running=0, failed=0)
        for run in unique:
            found = reuse(run, out_dir, bar.console)
            outcomes.update({run.run_id: found} if found else {})
            bar.advance(checking)
        todo = [run for run in unique if run.run_id not in outcomes]
        task = bar.add_task(f"{len(todo)} runs ({len(outcomes)} reused)", total=len(todo), running=0, failed=0)
        pending: dict[Future, Run] = {}
        queue = iter(todo)
        try:
            while True:
                # Only as many runs are submitted as can run, so "running" is exact.
                for run in itertools.islice(queue, max(0, pool.slots() - len(pending))):
                    pending[pool.submit(run)] = run
                if not pending:
                    break
                bar.update(task, running=len(pending))
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    run = pending.pop(future)
                    outcomes[run.run_id] = finish(run, future, pool)
                failed = sum(o.status == "failed" for o in outcomes.values())
                bar.update(task, advance=len(finished), running=len(pending), failed=failed)
        except KeyboardInterrupt:
            bar.console.print(f"[yellow]interrupted:[/yellow] waiting for the {len(pending)} running runs, "
                              "starting no other; rerun the same command to resume")
            pool.shutdown()
            outcomes.update({run.run_id: finish(run, future, pool) for future, run in pending.items()})
    return [outcomes.get(run.run_id, RunRecord(run, "not run")) for run in runs]


def finish(run: Run, future: Future, pool: Pool) -> RunRecord:
    try:
        result, error, seconds = pool.collect(run, future.result())
    except KeyboardInterrupt:  # Ctrl-C reached the worker too
        return RunRecord(run, "not run", error="interrupted")
    except Exception as err:  # the worker itself died (BrokenProcessPool, KilledWorker), or its MCAP did not arrive
        return RunRecord(run, "failed", error=one_line(err))
    if result and result.outcome == "aborted":  # it has a log, but not of the whole run: a failure
        return RunRecord(run, "failed", result, result.reason, seconds)
    return RunRecord(run, "done" if result else "failed", result, error, seconds)


# -------------------------------------------------------------------------------------- results

MACHINE_FIGURES = ("rss_mb", "cpu", "ticks_per_s")  # what a run measured of the machine, not of the experiment: not in results.csv


def rows_of(campaign: Campaign, outcomes: Sequence[RunRecord]) -> list[dict]:
    """One flat row per run: id, status, grid values, then every metric per joint."""
    return [{"run_id": o.run.run_id, "status": o.status, "error": o.error, "seconds": round(o.seconds, 2),
             **{c: o.run.values[c] for c in campaign.columns},
             **flatten({k: v for k, v in (as_dict(o.result) if o.result else {}).items() if k not in MACHINE_FIGURES})}
            for o in outcomes]


def write_csv(rows: Sequence[dict], path: Path) -> Path:
    columns = list(dict.fromkeys(key for row in rows for key in row))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, columns, restval="")
        writer.writeheader()
        # Lists (per-joint grid values) as JSON, so that the cell reads back as what was set.
        writer.writerows({k: json.dumps(v) if isinstance(v, list) else v for k, v in row.items()} for row in rows)
    return path


def summary_tables(campaign: Campaign, rows: Sequence[dict]) -> list[tuple[str, list[str], list[list[str]]]]:
    """Per metric, a row per grid cell: mean ± std over its seeds, per joint."""
    ok = [r for r in rows if r["status"] in ("done", "reused")]
    if not ok:
        return []
    cells = group(ok, list(campaign.axes))
    tables = []
    for metric, title in ROWS:
        joints = sum(1 for key in ok[0] if key.startswith(f"{metric}.j"))
        if joints == 0:
            continue
        header = [*campaign.axes, "runs", *(f"joint {j + 1}" for j in range(joints))]
        body = [[*map(str, cell), str(len(members)),
                 *(str(spread(r.get(joint_column(metric, j)) for r in members)) for j in range(joints))]
                for cell, members in cells]
        tables.append((title, header, body))
    return tables


def write_summary(campaign: Campaign, rows: Sequence[dict], out: Path, figures: Sequence[Path]) -> Path:
    from ctm.apps.report import markdown_table

    counts = {s: sum(r["status"] == s for r in rows) for s in ("done", "reused", "failed", "not run")}
    lines = [f"# Campaign {campaign.name}\n", campaign.description + "\n" if campaign.description else "",
             f"{len(rows)} runs: " + ", ".join(f"{n} {s}" for s, n in counts.items() if n) + ". "
             "Cells show mean ± sample standard deviation over the seeds. "
             f"Rerunning `ctm campaign {campaign.source}` with the same --out runs only what is missing.\n"]
    for title, header, body in summary_tables(campaign, rows):
        lines += [f"## {title}\n", markdown_table(header, body)]
    lines += [f"![{f.stem}]({f.name})\n" for f in figures]
    failures = [r for r in rows if r["status"] in ("failed", "not run")]
    if failures:
        lines += ["## Failures\n", markdown_table(["run", "status", "error"],
                                                  [[r["run_id"], r["status"], r["error"]] for r in failures])]
    path = out / "summary.md"
    path.write_text("\n".join(lines))
    return path


def write_results(campaign: Campaign, outcomes: Sequence[RunRecord], out: Path) -> list[Path]:
    from ctm.apps.report import plot_metric

    out.mkdir(parents=True, exist_ok=True)
    rows = rows_of(campaign, outcomes)
    ok = [r for r in rows if r["status"] in ("done", "reused")]
    figures = []
    for plot in campaign.plots if ok else ():
        series = plot.series if plot.series is not None else [a for a in campaign.axes if a != plot.x]
        name = f"{plot.metric}-vs-{plot.x.rsplit('.', 1)[-1]}.png"
        figures.append(plot_metric(ok, plot.metric, plot.x, series, out / name))
    return [write_csv(rows, out / "results.csv"), write_summary(campaign, rows, out, figures), *figures]


def run_campaign(campaign: Campaign, out: Path, where: Workers) -> list[RunRecord]:
    outcomes = execute_all(campaign.runs, out / "runs", where)
    write_results(campaign, outcomes, out)
    return outcomes


def refuse(message: str) -> NoReturn:
    """Bad input, or a cluster that cannot take the runs: one line, exit 2."""
    fail(message)


WorkersOption = Annotated[Optional[int], typer.Option(
    help="runs at a time [default: what the machine sustains; with --scheduler, what the workers offer]")]
SchedulerOption = Annotated[Optional[str], typer.Option(
    envvar="DASK_SCHEDULER_ADDRESS", show_default=False,
    help="run on the Dask cluster of this scheduler, tcp://HOST:PORT (docs/reproduction.md: Campaigns on a Dask cluster)")]


def command(
    campaign_file: Annotated[str, typer.Argument(help="campaign TOML, or the name of a built-in campaign",
                                                 show_default=False)],
    workers: WorkersOption = None,
    out: Annotated[Optional[Path], typer.Option(help="results directory [default: campaigns/<name>]")] = None,
    inproc: Annotated[bool, typer.Option("--inproc", help="plant and controller in one process, no Zenoh")] = False,
    scheduler: SchedulerOption = None,
) -> None:
    """Run a grid of scenarios times seeds in parallel; rerun to resume. Exits 1 if any run failed."""
    from ctm.apps.cluster import ClusterError

    try:
        campaign = load_campaign(campaign_file)
    except CampaignError as error:
        refuse(str(error))
    where = where_of("inproc" if inproc else "zenoh", workers, scheduler)
    out = out or Path("campaigns") / campaign.name
    # SIGTERM stops a campaign as Ctrl-C does: what is done is written, the rest resumes later.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        outcomes = run_campaign(campaign, out, where)
    except ClusterError as error:
        refuse(str(error))
    counts = {s: sum(o.status == s for o in outcomes) for s in ("done", "reused", "failed", "not run")}
    done(f"{campaign.name}: " + ", ".join(f"{n} {s}" for s, n in counts.items()) + f" → {out}/summary.md")
    raise typer.Exit(130 if counts["not run"] else 1 if counts["failed"] else 0)
