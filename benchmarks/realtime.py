"""A realtime run of paper-panda6 next to the bare ping-pong, measured in the same invocation.

First the ping-pong (benchmarks/pingpong.py: Zenoh alone, same rate, same publisher settings),
then the distributed realtime run over the same loopback, so both see the same machine state.
Reports deadline misses and round-trip p50/p99/max of each, and the loop's over the baseline's.

    python benchmarks/realtime.py [--seconds 10] [--scenario paper-panda6] [--json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rich.console import Console
from rich.table import Table

from common.scenario import load_scenario
from ctm.launch import run_distributed
from ctm.scheduling import RT_PRIORITY
from ctm.pingpong import ping


def measure(name: str, seconds: float, out: Path, rt_priority: int) -> dict:
    scenario = load_scenario(name, [f"duration={seconds:g}", "clock.mode=realtime"])
    baseline = ping(seconds, scenario.clock.rate, rt_priority=rt_priority)
    run = run_distributed(scenario, out, rt_priority=rt_priority)
    ratio = {q: run["rtt_us"][q] / baseline["rtt_us"][q] for q in ("p50", "p99", "max")}
    return {"scenario": name, "seconds": seconds, "rt_priority": rt_priority, "sched_fifo": baseline["sched_fifo"],
            "ticks": run["steps"], "deadline_misses": run["deadline_misses"],
            "loop_rtt_us": run["rtt_us"], "pingpong_rtt_us": baseline["rtt_us"], "ratio": ratio, "mcap": run["mcap"]}


def table(report: dict) -> Table:
    misses = report["deadline_misses"]
    scheduling = f"SCHED_FIFO {report['rt_priority']}" if report["sched_fifo"] else "normal scheduling"
    table = Table(title=f"{report['scenario']} realtime, {report['seconds']:g} s, {scheduling}: {misses} deadline "
                        f"misses of {report['ticks']} ticks ({100 * misses / report['ticks']:.2f} %)")
    for column in ("round trip [µs]", "ctm loop", "bare ping-pong", "ratio"):
        table.add_column(column, justify="right")
    for q in ("p50", "p99", "max"):
        table.add_row(q, f"{report['loop_rtt_us'][q]:.0f}", f"{report['pingpong_rtt_us'][q]:.0f}",
                      f"{report['ratio'][q]:.1f}×")
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--scenario", default="paper-panda6")
    parser.add_argument("--out", type=Path, default=Path("runs/benchmarks"))
    parser.add_argument("--rt-priority", type=int, default=RT_PRIORITY,
                        help="SCHED_FIFO priority of both loops' processes (0: normal scheduling)")
    parser.add_argument("--json", action="store_true", help="print a JSON object")
    args = parser.parse_args()
    report = measure(args.scenario, args.seconds, args.out, args.rt_priority)
    if args.json:
        print(json.dumps(report))
    else:
        Console().print(table(report))
        Console().print(f"log: {report['mcap']}")


if __name__ == "__main__":
    main()
