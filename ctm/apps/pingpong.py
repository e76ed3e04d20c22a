"""Bare zenoh-python ping-pong between two processes of this machine, over the link a local run's
services use (lockstep's unpaced, realtime's paced): the transport's own round trip, as a baseline.

Two processes, one peer each, the publishers set up as the realtime loop's State and Torque
(`publisher_options(..., "realtime")`). The ping side puts a payload at `rate` Hz on the absolute
schedule t0 + k/rate and waits for the echo on its subscriber's channel; the pong side echoes
every sample from its channel. Nothing but Zenoh and the clock is in the loop.

    python -m ctm.apps.pingpong --seconds 10      (the baseline of `ctm bench` and of benchmarks/)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from ctm.runtime.clock import wait_until
from ctm.apps.launch import local_endpoint
from ctm.runtime.scheduling import RT_PRIORITY, realtime_priority
from ctm.runtime.transport import publisher_options, zenoh_config

PING, PONG = "ctm-bench/ping", "ctm-bench/pong"


def pong(endpoint: str) -> None:
    """Echo every ping until the ping side sends an empty payload."""
    with zenoh.open(zenoh_config(connect=[endpoint])) as session:
        sub = session.declare_subscriber(PING)
        pub = session.declare_publisher(PONG, **publisher_options("torque", "realtime"))
        session.liveliness().declare_token(PONG)
        while payload := sub.recv().payload.to_bytes():
            pub.put(payload)


def ping(seconds: float = 10.0, rate: float = 1000.0, size: int = 130, count: int | None = None,
         rt_priority: int = RT_PRIORITY) -> dict:
    """Round trips [µs] of `seconds` × `rate` pings of `size` bytes against a pong process.
    `rate` 0 sends each ping as soon as the last echo is in (`count` of them): the closed loop's
    own limit. Both sides run at the SCHED_FIFO `rt_priority` of a realtime ctm service, where
    allowed (the result says whether)."""
    with realtime_priority(rt_priority) as refused:
        return {**exchange(seconds, rate, size, count), "sched_fifo": bool(rt_priority) and refused is None}


def exchange(seconds: float, rate: float, size: int, count: int | None) -> dict:
    """Over the link a local run of its kind uses (`local_endpoint`): unpaced, a lockstep run's; paced,
    a realtime run's."""
    with tempfile.TemporaryDirectory(prefix="ctm-pingpong-") as scratch:
        endpoint = local_endpoint(Path(scratch), "realtime" if rate else "lockstep")
        return exchange_at(endpoint, seconds, rate, size, count)


def exchange_at(endpoint: str, seconds: float, rate: float, size: int, count: int | None) -> dict:
    with zenoh.open(zenoh_config(listen=[endpoint])) as session:
        echoes = session.declare_subscriber(PONG)
        alive = session.liveliness().declare_subscriber(PONG, history=True)
        pub = session.declare_publisher(PING, **publisher_options("state", "realtime"))
        peer = subprocess.Popen([sys.executable, "-m", "ctm.apps.pingpong", "--pong", endpoint])
        try:
            wait_for_token(alive, peer)
            began = time.perf_counter()
            rtt = rounds(pub, echoes, count or int(seconds * rate), round(1e9 / rate) if rate else 0, size)
            elapsed = time.perf_counter() - began
        finally:
            pub.put(b"")
            peer.wait(timeout=10)
    p50, p99 = np.percentile(rtt, [50, 99])
    return {"rate_hz": rate, "payload_bytes": size, "rounds": int(rtt.size), "achieved_hz": rtt.size / elapsed,
            "over_period": float(np.mean(rtt > 1e6 / rate)) if rate else 0.0,
            "rtt_us": {"p50": float(p50), "p99": float(p99), "max": float(rtt.max())}}


def wait_for_token(alive: zenoh.Subscriber, peer: subprocess.Popen, timeout: float = 20.0) -> None:
    """Return once the pong side is subscribed and has said so."""
    deadline = time.monotonic() + timeout
    while alive.try_recv() is None:
        if peer.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"the pong process did not come up within {timeout:g} s")
        time.sleep(0.01)


def rounds(pub: zenoh.Publisher, echoes: zenoh.Subscriber, count: int, period_ns: int, size: int) -> np.ndarray:
    payload = bytes(size)
    rtt = np.empty(count)
    start = time.perf_counter_ns() + period_ns
    for k in range(count):
        wait_until(start + k * period_ns)
        sent = time.perf_counter_ns()
        pub.put(payload)
        echoes.recv()
        rtt[k] = (time.perf_counter_ns() - sent) / 1e3
    return rtt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--size", type=int, default=130, help="payload bytes (a 6-joint State is about 130)")
    parser.add_argument("--rt-priority", type=int, default=RT_PRIORITY, help="SCHED_FIFO priority (0: none)")
    parser.add_argument("--pong", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.pong:
        pong(args.pong)
    else:
        print(json.dumps(ping(args.seconds, args.rate, args.size, rt_priority=args.rt_priority)))


if __name__ == "__main__":
    main()
