"""The tick clock: absolute deadlines, and the timer slack that lets it sleep instead of spin."""

from __future__ import annotations

import ctypes
import sys
import threading
import time

import pytest

from ctm.clock import tighten_timer_slack, wait_until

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
