"""The transport's own limit: bare zenoh-python ping-pong over a sweep of payload sizes and rates,
and the ctm loop's round trip placed against it, all measured in one invocation.

For each payload (a 2-joint State is ~70 bytes, a 6-joint one ~130; 1 KiB to 64 KiB stand for
richer messages such as images of the tool or batched telemetry) the ping-pong runs closed loop
(each ping as soon as the last echo is in: the highest rate a 1-in-1-out loop can reach) and
paced at each rate. "over period" is the share of round trips longer than the period: the deadline
misses a control loop at that rate would see with nothing but Zenoh in it. Last, a realtime run of
the scenario gives the ctm loop's round trip, reported as a ratio to the paced ping-pong at the
scenario's rate and the smallest payload (the size class of its State).

    python benchmarks/transport_limit.py [--seconds 2] [--sizes 130,1024,16384,65536]
                                         [--rates 1000,2000,5000] [--scenario paper-panda6]
                                         [--rt-priority 20] [--json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rich.console import Console
from rich.table import Table

from ctm.common.result import as_dict
from ctm.common.scenario import load_scenario
from ctm.apps.launch import run_distributed
from ctm.runtime.scheduling import RT_PRIORITY
from ctm.apps.pingpong import ping

CLOSED_LOOP_ROUNDS = 5000


def sweep(sizes: list[int], rates: list[float], seconds: float, rt_priority: int) -> list[dict]:
    rows = []
    for size in sizes:
        rows.append(ping(size=size, rate=0.0, count=CLOSED_LOOP_ROUNDS, rt_priority=rt_priority))
        rows += [ping(seconds, rate, size, rt_priority=rt_priority) for rate in rates]
    return rows


def loop_against(rows: list[dict], scenario_name: str, seconds: float, out: Path, rt_priority: int) -> dict:
    scenario = load_scenario(scenario_name, [f"duration={seconds:g}", "clock.mode=realtime"])
    run = run_distributed(scenario, out, rt_priority=rt_priority)
    smallest = min(r["payload_bytes"] for r in rows)
    baseline = next(r for r in rows if r["rate_hz"] == scenario.clock.rate and r["payload_bytes"] == smallest)
    rtt = as_dict(run.rtt_us)
    return {"scenario": scenario_name, "ticks": run.steps, "deadline_misses": run.gateway.missed, "rtt_us": rtt,
            "baseline": baseline, "ratio": {q: rtt[q] / baseline["rtt_us"][q] for q in ("p50", "p99", "max")}}


def table(rows: list[dict]) -> Table:
    fifo = rows[0]["sched_fifo"]
    table = Table(title=f"bare zenoh-python ping-pong on loopback, {'SCHED_FIFO' if fifo else 'normal scheduling'}")
    for column in ("payload [B]", "rate", "achieved [Hz]", "p50 [µs]", "p99 [µs]", "max [µs]", "over period"):
        table.add_column(column, justify="right")
    for r in rows:
        paced = r["rate_hz"] > 0
        table.add_row(f"{r['payload_bytes']}", f"{r['rate_hz']:g} Hz" if paced else "unpaced",
                      f"{r['achieved_hz']:.0f}", *(f"{r['rtt_us'][q]:.0f}" for q in ("p50", "p99", "max")),
                      f"{100 * r['over_period']:.2f} %" if paced else "—")
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="per paced point, and of the ctm run")
    parser.add_argument("--sizes", default="130,1024,16384,65536")
    parser.add_argument("--rates", default="1000,2000,5000")
    parser.add_argument("--scenario", default="paper-panda6")
    parser.add_argument("--out", type=Path, default=Path("runs/benchmarks"))
    parser.add_argument("--rt-priority", type=int, default=RT_PRIORITY,
                        help="SCHED_FIFO priority of every process measured (0: normal scheduling)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = sweep([int(s) for s in args.sizes.split(",")], [float(r) for r in args.rates.split(",")], args.seconds,
                 args.rt_priority)
    loop = loop_against(rows, args.scenario, args.seconds, args.out, args.rt_priority)
    if args.json:
        print(json.dumps({"pingpong": rows, "loop": loop}, indent=2))
        return
    console = Console()
    console.print(table(rows))
    console.print(f"{loop['scenario']} realtime, {loop['ticks']} ticks: {loop['deadline_misses']} deadline misses; "
                  "round trip " + ", ".join(f"{q} {loop['rtt_us'][q]:.0f} µs ({loop['ratio'][q]:.1f}× ping-pong)"
                                            for q in ("p50", "p99", "max")), highlight=False)


if __name__ == "__main__":
    main()
