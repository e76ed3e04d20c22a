"""Waiting for an absolute time on the wall clock, for loops that must not drift."""

from __future__ import annotations

import ctypes
import sys
import time

# Spin, not sleep, for the last 0.2 ms before a deadline: with a 1 µs timer slack, a sleep here
# overshoots by 40 µs (p50) to 110 µs (p99); Linux's default 50 µs slack doubles that.
SPIN_NS = 200_000
PR_SET_TIMERSLACK = 29


def tighten_timer_slack(ns: int = 1000) -> bool:
    """Ask Linux to wake this thread's sleeps within `ns` of their time (prctl PR_SET_TIMERSLACK),
    so that a tick loop can sleep most of a period instead of spinning it. False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0) == 0


def wait_until(deadline_ns: int) -> int:
    """Return at `deadline_ns` (perf_counter ns), or at once if it has passed; returns how late
    (ns) the caller already was. Schedule on t0 + k·T and pass that here: lateness then never
    accumulates over a run."""
    left = deadline_ns - time.perf_counter_ns()
    if left > SPIN_NS:
        time.sleep((left - SPIN_NS) / 1e9)
    while time.perf_counter_ns() < deadline_ns:
        time.sleep(0)  # releases the GIL, so that Zenoh callbacks can stamp arrivals meanwhile
    return max(0, -left)
