"""A realtime run placed by `ctm run --on` next to the same services started by hand, over the same hosts.

The hosts are network namespaces (ctm.apps.hosts, as tests/test_agent_hosts.py makes them: a router
host "hub", a drive host, a controller host and the operator's "desk", an agent on each); in alternating rounds, the
run placed from the operator's host (plant on the drive host, controller on the controller host,
recorder on the hub), then `ctm serve` started by hand on the same hosts with the same configs and
router. Reports each round's deadline misses, round trip and wall time. Needs root and iproute2.

    sudo python benchmarks/placed.py [--rounds 3] [--seconds 10] [--scenario paper-panda6]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgspec

from ctm.common.metrics import evaluate
from ctm.common.result import RunResult
from ctm.common.scenario import load_scenario, to_json
from ctm.apps.hosts import Star, agents_on_hosts, placed_run
from ctm.runtime.log import read_log
from ctm.runtime.runkey import write_fleet_key, write_key

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
PLACEMENT = {"plant": "drive", "controller": "ctl", "recorder": "hub"}
LEAVES = {"drive": [], "ctl": [], "desk": []}  # the hub, the router's host, has an agent too


def placed(net: Star, root: Path, scenario: str, sets: list[str]) -> RunResult:
    on = ",".join(f"{service}={host}" for service, host in PLACEMENT.items())
    out = subprocess.run([*placed_run(net.endpoint("desk"), root / "placed", on, *sets, prefix=net.prefix("desk")),
                          scenario], capture_output=True, text=True, timeout=600)
    if not out.stdout:
        raise SystemExit(f"the placed run printed nothing (exit {out.returncode}): {out.stderr.strip()}")
    return msgspec.convert(json.loads(out.stdout), RunResult)  # its outcome, mcap and placement besides


def by_hand(net: Star, root: Path, spec: Path, run: str) -> RunResult:
    key, mcap = root / f"{run}.key", root / f"{run}.mcap"
    write_key(key, run)
    shared = [str(spec), "--run", run, "--peer-timeout", "60", "--key-file", str(key), "--config",
              str(DEPLOY / "agent.json5")]
    procs = [subprocess.Popen([*net.prefix(host), sys.executable, "-m", "ctm.services.serve", service, *shared, "--connect",
                               net.endpoint(host), *(["--out", str(mcap)] if service == "recorder" else [])],
                              stderr=subprocess.DEVNULL) for service, host in PLACEMENT.items()]
    for proc in procs:
        proc.wait(timeout=600)
    log = read_log(mcap)
    return evaluate(log.trace, complete=log.complete)


def line(way: str, round_: int, result: RunResult, seconds: float) -> str:
    rtt = result.rtt_us
    return (f"{way:8} round {round_}: {result.gateway.missed:5} of {result.steps} deadlines missed, round trip "
            f"p50/p99/max {rtt.p50:.0f}/{rtt.p99:.0f}/{rtt.max:.0f} µs, wall {seconds:.1f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--scenario", default="paper-panda6")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        os.environ["CTM_FLEET_KEY"] = str(Path(scratch) / "fleet.key")  # the agents' and the operator's
        write_fleet_key(Path(scratch) / "fleet.key")
        with agents_on_hosts(Path(scratch), DEPLOY, LEAVES) as net:
            rounds(net, Path(scratch), args)


def rounds(net: Star, root: Path, args: argparse.Namespace) -> None:
    sets = [f"duration={args.seconds:g}", "clock.mode=realtime"]
    spec = root / "scenario.json"
    spec.write_bytes(to_json(load_scenario(args.scenario, sets)))
    for round_ in range(args.rounds):
        for way, run in (("placed", lambda: placed(net, root, args.scenario, sets)),
                         ("by hand", lambda: by_hand(net, root, spec, f"by-hand-{round_}"))):
            started = time.monotonic()
            result = run()
            print(line(way, round_, result, time.monotonic() - started), flush=True)


if __name__ == "__main__":
    main()
