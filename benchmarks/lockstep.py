"""Lockstep throughput over Zenoh against the transport's own limit, measured in the same run.

A lockstep tick is one State → Torque round trip plus the work on both sides, so its rate is
bounded by the bare zenoh-python ping-pong sent back to back (`pingpong.ping` unpaced) and by
the in-process loop (`run_inproc`, no transport). Start-up is taken out by timing a short and a
long run and using the difference.

    python benchmarks/lockstep.py [--scenario paper-panda6] [--seconds 8]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from ctm.inproc import run_inproc
from common.scenario import load_scenario
from ctm.launch import run_distributed
from ctm.pingpong import ping


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def lockstep_rate(name: str, seconds: float, out: Path) -> float:
    """Ticks per second of wall time over Zenoh, start-up and shut-down excluded."""
    short, long = (load_scenario(name, [f"duration={d:g}"]) for d in (0.2, seconds))
    t_short = timed(lambda: run_distributed(short, out, progress=False))
    t_long = timed(lambda: run_distributed(long, out, progress=False))
    return (long.steps - short.steps) / (t_long - t_short)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-panda6")
    parser.add_argument("--seconds", type=float, default=8.0)
    args = parser.parse_args()
    inproc_scenario = load_scenario(args.scenario, [f"duration={args.seconds:g}"])
    inproc = inproc_scenario.steps / timed(lambda: run_inproc(inproc_scenario))
    # Back to back, each ping as soon as the last echo is in; at normal priority, as lockstep runs.
    transport = ping(rate=0.0, count=5000, rt_priority=0)
    limit = 1e6 / transport["rtt_us"]["p50"]
    with tempfile.TemporaryDirectory() as out:
        lockstep = lockstep_rate(args.scenario, args.seconds, Path(out))
    print(f"{args.scenario}, lockstep over Zenoh vs its bounds (ticks or round trips per second):")
    serial = 1.0 / (1.0 / limit + 1.0 / inproc)  # a tick's transport and computing, one after the other
    print(f"  in-process loop                   {inproc:7.0f}")
    print(f"  bare ping-pong, back to back      {limit:7.0f}   (p50 round trip {transport['rtt_us']['p50']:.0f} µs)")
    print(f"  both in series (the bound)        {serial:7.0f}")
    print(f"  lockstep over Zenoh               {lockstep:7.0f}   = {lockstep / serial:.2f} of the bound, "
          f"{lockstep / inproc:.2f} of in-process, {lockstep / 1000:.2f}× real time at 1 kHz")


if __name__ == "__main__":
    main()
