"""How soon `ctm arm` takes a tripped plant out of its safe state, on a loaded machine at 1 kHz.

A realtime paper-2link at 1 kHz runs as three services started by hand, with a busy loop on every
core beside it (`--hogs`, default one per core). In each round the controller is stopped for 0.5 s
(the watchdog trips), then `ctm arm RUN --key-file …` is started, and the time from its start to
its exit with "re-armed at tick K" is measured, next to the start of a bare `python -c pass` in the
same round (the baseline: what no command can beat). Prints each round and the median.
`--prefix` starts both under a command of the operator's, e.g. `chrt -f 10` (SCHED_FIFO 10: ahead
of the busy loops, behind the plant's and controller's 20).

    python benchmarks/arm.py [--rounds 5] [--hogs N] [--prefix "chrt -f 10"]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import shlex
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ctm.apps.launch import Services, commands, free_port
from ctm.common.scenario import load_scenario, to_json
from ctm.runtime.runkey import write_key

RUN = "arm-bench"


def hog() -> None:
    while True:
        pass


def timed(argv: list[str]) -> tuple[float, subprocess.CompletedProcess]:
    started = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    return time.perf_counter() - started, done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--hogs", type=int, default=os.cpu_count() or 2)
    parser.add_argument("--prefix", default="", help="a command both are started under, e.g. 'chrt -f 10'")
    args = parser.parse_args()
    prefix = shlex.split(args.prefix)
    scenario = load_scenario("paper-2link", [f"duration={10 + 4 * args.rounds}", "clock.mode=realtime",
                                             "gateway.watchdog_misses=200", "gateway.watchdog_timeout=0.2"])
    hogs = [multiprocessing.Process(target=hog, daemon=True) for _ in range(args.hogs)]
    with tempfile.TemporaryDirectory() as scratch:
        root, endpoint = Path(scratch), f"tcp/127.0.0.1:{free_port()}"
        spec, key = root / "scenario.json", root / "run.key"
        spec.write_bytes(to_json(scenario))
        write_key(key, RUN)
        services = Services(commands(spec, RUN, root / f"{RUN}.mcap", endpoint, 30.0, key), root)
        arm = [*prefix, sys.executable, "-m", "ctm.entry", "arm", RUN, "--key-file", str(key), "--connect", endpoint]
        try:
            while services.tick < 2000:
                time.sleep(0.05)
            for h in hogs:
                h.start()
            figures = []
            for round_ in range(args.rounds):
                services.procs["controller"].send_signal(signal.SIGSTOP)
                time.sleep(0.5)
                services.procs["controller"].send_signal(signal.SIGCONT)
                time.sleep(0.5)
                baseline, _ = timed([*prefix, sys.executable, "-c", "pass"])
                took, done = timed(arm)
                figures.append((took, baseline))
                print(f"round {round_}: ctm arm {took * 1e3:.0f} ms ({done.stdout.strip() or done.stderr.strip()}), "
                      f"python -c pass {baseline * 1e3:.0f} ms, ratio {took / baseline:.1f}", flush=True)
                time.sleep(1.0)
            took = statistics.median(f[0] for f in figures)
            baseline = statistics.median(f[1] for f in figures)
            print(f"median: ctm arm {took * 1e3:.0f} ms, python -c pass {baseline * 1e3:.0f} ms, "
                  f"ratio {took / baseline:.1f}, with {args.hogs} busy loops on {os.cpu_count()} cores at 1 kHz"
                  + (f", both under {args.prefix}" if prefix else ""))
        finally:
            for h in hogs:
                h.terminate()
            services.stop()


if __name__ == "__main__":
    main()
