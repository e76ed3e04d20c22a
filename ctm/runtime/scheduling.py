"""How Linux schedules a realtime service: a fixed real-time priority and a tight timer slack.

A 1 kHz loop on a shared machine misses deadlines when the scheduler hands its core to something
else (the recorder, another run, the test runner), not because the work takes a millisecond. So a
realtime plant and controller ask for SCHED_FIFO, as libfranka's clients do, before they open
their Zenoh session: the session's threads, started afterwards, inherit it. Where the process may
not (no root or CAP_SYS_NICE, a container without it, not Linux) the service says so and runs at
normal priority.
"""

from __future__ import annotations

import ctypes
import os
import sys
from contextlib import contextmanager
from typing import Iterator

PR_SET_TIMERSLACK = 29
RT_PRIORITY = 20  # of a realtime plant and controller: above any normal task, below the kernel's threads


def tighten_timer_slack(ns: int = 1000) -> bool:
    """Ask Linux to wake this thread's sleeps within `ns` of their time (prctl PR_SET_TIMERSLACK),
    so that a tick loop can sleep most of a period instead of spinning it. False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0) == 0


@contextmanager
def realtime_priority(priority: int) -> Iterator[str | None]:
    """The calling thread, and the threads and processes it starts meanwhile, under SCHED_FIFO at
    `priority` (1–99; 0 leaves the scheduling alone). Yields why it could not be, or None. The
    calling thread is back to normal scheduling on exit; what it started keeps its priority.
    (SCHED_RESET_ON_FORK is no help here: it resets new threads too.)"""
    refused = fifo(priority) if priority else None
    try:
        yield refused
    finally:
        if priority and refused is None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def fifo(priority: int) -> str | None:
    if not hasattr(os, "sched_setscheduler"):
        return f"no SCHED_FIFO on {sys.platform}"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as err:
        return err.strerror or str(err)
    return None
