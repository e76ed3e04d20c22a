"""Waiting for an absolute time on the wall clock, for loops that must not drift."""

from __future__ import annotations

import time

# Spin, not sleep, for the last 0.2 ms before a deadline: with a 1 µs timer slack
# (ctm.runtime.scheduling), a sleep here overshoots by 40 µs (p50) to 110 µs (p99); Linux's default 50 µs
# slack doubles that.
SPIN_NS = 200_000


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
