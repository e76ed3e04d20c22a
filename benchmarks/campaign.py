"""Campaign throughput: runs per minute in this machine's process pool and through a Dask cluster of
the same cores, measured in the same run.

The cluster is a Dask LocalCluster laid out as the README starts a machine's worker: one worker
process whose threads and `zenoh` resource hold as many runs as the local pool runs at once
(`default_workers`). Both run the same campaign (paper-2link, PM and OB over seeds) into fresh out
directories, alternating for --rounds rounds so that whatever else loads the machine falls on both.
Per run it reports the run's own wall time where it ran (`seconds` in results.csv) and what each
way adds on top of it (wall time × runs at a time / runs − that).

With --concurrency, it runs the local pool only, at each number of runs at a time given (alternating,
round by round; `auto`: as a campaign chooses it, by measured throughput), and reports runs per
minute against it.

    python benchmarks/campaign.py [--runs 8] [--seconds 2] [--rounds 2] [--inproc] [--concurrency 1,2,3,auto]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import dask
from distributed import LocalCluster
from rich.console import Console

from ctm.apps.campaign import RunRecord, execute_all, load_campaign
from ctm.apps.pool import Local, Workers, default_workers
from ctm.apps.cluster import RESOURCE, Cluster


def campaign_file(folder: Path, runs: int, seconds: float) -> Path:
    path = folder / "bench.toml"
    path.write_text(f'base = "paper-2link"\nseeds = {max(1, runs // 2)}\n[set]\nduration = {seconds}\n'
                    '[grid]\n"control.method" = ["PM", "OB"]\n')
    return path


def timed_round(spec: Path, out: Path, where: Workers) -> tuple[float, list[RunRecord]]:
    runs = load_campaign(str(spec)).runs
    start = time.perf_counter()
    outcomes = execute_all(runs, out / "runs", where, Console(stderr=True, quiet=True))
    return time.perf_counter() - start, outcomes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=8, help="runs per campaign (PM and OB over runs/2 seeds)")
    parser.add_argument("--seconds", type=float, default=2.0, help="simulated duration of each run")
    parser.add_argument("--rounds", type=int, default=2, help="local and cluster campaigns, alternating")
    parser.add_argument("--inproc", action="store_true", help="plant and controller in one process, no Zenoh")
    parser.add_argument("--concurrency", help="runs at a time to compare in the local pool, e.g. 1,2,3,4; "
                                              "`auto`: as many as measured throughput says (a campaign's default)")
    args = parser.parse_args()
    backend = "inproc" if args.inproc else "zenoh"
    if args.concurrency:
        sweep(backend, [None if n == "auto" else int(n) for n in args.concurrency.split(",")], args)
        return
    slots = default_workers(backend)
    figures: dict[str, list[tuple[float, list[RunRecord]]]] = {"local": [], "cluster": []}
    # As the README starts workers: not daemonic, so that the runs go to processes of their own.
    with tempfile.TemporaryDirectory() as tmp, dask.config.set({"distributed.worker.daemon": False}), \
            LocalCluster(n_workers=1, threads_per_worker=slots, resources={RESOURCE: slots},
                         dashboard_address=":0") as cluster:
        spec = campaign_file(Path(tmp), args.runs, args.seconds)
        ways: dict[str, Workers] = {"local": Local(backend, slots),
                                  "cluster": Cluster(cluster.scheduler_address, backend)}
        for i in range(args.rounds):
            for name, where in ways.items():
                figures[name].append(timed_round(spec, Path(tmp) / f"{name}-{i}", where))
    report(figures, backend, slots, args)


def sweep(backend: str, concurrency: list[int | None], args) -> None:
    """Runs per minute of the local pool at each number of runs at a time (None: chosen by measured
    throughput), rounds alternating."""
    figures: dict[int | None, list[tuple[float, list[RunRecord]]]] = {n: [] for n in concurrency}
    with tempfile.TemporaryDirectory() as tmp:
        spec = campaign_file(Path(tmp), args.runs, args.seconds)
        for i in range(args.rounds):
            for n in concurrency:
                figures[n].append(timed_round(spec, Path(tmp) / f"{n}-{i}", Local(backend, n)))
    print(f"paper-2link campaigns of {args.runs} runs × {args.seconds:g} s, {backend}, {args.rounds} rounds "
          f"alternating; default_workers gives {default_workers(backend)} on {os.cpu_count()} cores:")
    for n, rounds in figures.items():
        failed = sum(o.status != "done" for _, outcomes in rounds for o in outcomes)
        rates = [60 * len(outcomes) / wall for wall, outcomes in rounds]
        print(f"  {Local(backend, n)}: {statistics.median(rates):6.1f} runs/min (rounds: "
              f"{', '.join(f'{r:.1f}' for r in rates)})" + (f"; {failed} NOT DONE" if failed else ""))


def report(figures: dict[str, list[tuple[float, list[RunRecord]]]], backend: str, slots: int, args) -> None:
    print(f"paper-2link campaigns of {args.runs} runs × {args.seconds:g} s, {backend}, {slots} runs at a time, "
          f"{args.rounds} rounds alternating:")
    rates = {}
    for name, rounds in figures.items():
        failed = sum(o.status != "done" for _, outcomes in rounds for o in outcomes)
        wall = sum(w for w, _ in rounds)
        count = sum(len(outcomes) for _, outcomes in rounds)
        rates[name] = 60 * count / wall
        own = statistics.mean(o.seconds for _, outcomes in rounds for o in outcomes)
        per_round = ", ".join(f"{60 * len(o) / w:.1f}" for w, o in rounds)
        print(f"  {name:8} {rates[name]:6.1f} runs/min (rounds: {per_round}); per run {own:.2f} s where it ran "
              f"+ {wall * slots / count - own:.2f} s around it" + (f"; {failed} NOT DONE" if failed else ""))
    print(f"  cluster / local: {rates['cluster'] / rates['local']:.2f}")


if __name__ == "__main__":
    main()
