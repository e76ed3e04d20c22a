"""The tick clock and its scheduling: absolute deadlines, the timer slack that lets a loop sleep instead
of spin, and the real-time priority of a realtime service."""

from __future__ import annotations

import ctypes
import os
import subprocess
import sys
import threading
import time

import pytest

from ctm.runtime.clock import wait_until
from ctm.runtime.scheduling import realtime_priority, tighten_timer_slack

PR_GET_TIMERSLACK = 30


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux's")
def test_the_timer_slack_is_tightened_for_the_calling_thread_only() -> None:
    get = ctypes.CDLL(None).prctl
    seen = {}

    def tighten() -> None:
        seen["ok"] = tighten_timer_slack(1000)
        seen["slack"] = get(PR_GET_TIMERSLACK, 0, 0, 0, 0)

    before = get(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    worker = threading.Thread(target=tighten)
    worker.start()
    worker.join()
    assert seen == {"ok": True, "slack": 1000}
    assert get(PR_GET_TIMERSLACK, 0, 0, 0, 0) == before


def test_wait_until_never_returns_early_and_reports_how_late_the_caller_was() -> None:
    start = time.perf_counter_ns()
    deadlines = [start + k * 2_000_000 for k in range(1, 6)]  # every 2 ms
    for deadline in deadlines:
        wait_until(deadline)  # how late it was depends on this busy machine: not asserted
        assert time.perf_counter_ns() >= deadline
    passed = time.perf_counter_ns() - 3_000_000
    assert wait_until(passed) >= 3_000_000


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no SCHED_FIFO here")
@pytest.mark.processes
def test_realtime_priority_holds_inside_the_block_and_is_inherited_by_what_it_starts() -> None:
    seen = {}
    with realtime_priority(20) as refused:
        if refused:
            pytest.skip(f"SCHED_FIFO refused here: {refused}")
        worker = threading.Thread(target=lambda: seen.update(thread=os.sched_getscheduler(0)))
        worker.start()
        worker.join()
        seen["child"] = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                                       capture_output=True, text=True, check=True).stdout.strip()
        seen["inside"] = os.sched_getscheduler(0)
    assert seen == {"thread": os.SCHED_FIFO, "child": str(os.SCHED_FIFO), "inside": os.SCHED_FIFO}
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_asking_for_no_priority_changes_nothing() -> None:
    before = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    with realtime_priority(0) as refused:
        assert refused is None
        assert (os.sched_getscheduler(0) if before is not None else None) == before
