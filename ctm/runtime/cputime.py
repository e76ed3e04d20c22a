"""The CPU time this process has used, in all and per thread pool, from Linux's /proc; and the
line in which a service says it as it exits (`ctm serve --cpu-report`), for its launcher.

A service's loop runs in its main thread; Zenoh's runtime runs in threads of its own, named by
their pool (`rx-0`, `tx-0`, `net-0`, `app-0`, `acc-0` …); zenoh-python runs the subscribers'
Python callbacks in threads it starts unnamed, which end with the session: what they used is
`ended` (the process's total less its live threads').
Read once, at the end, it costs the loop nothing.
"""

from __future__ import annotations

import os
import re
import resource

import msgspec

from ctm.common.result import CpuUse
from ctm.runtime.cores import available

TICKS_PER_S = os.sysconf("SC_CLK_TCK")
POOL = re.compile(r"[-_ ]?\d+$")  # a thread name's number in its pool: `rx-3` → `rx`
PREFIX = "cpu "  # the report's line on the service's stdout


def cpu_of_stat(text: str) -> tuple[str, float]:
    """(thread name, user + system CPU seconds) of one /proc …/stat line."""
    name = text[text.index("(") + 1:text.rindex(")")]
    fields = text[text.rindex(")") + 2:].split()
    return name, (int(fields[11]) + int(fields[12])) / TICKS_PER_S  # utime and stime, fields 14 and 15


def pools() -> dict[str, float]:
    """CPU seconds of this process's live threads by pool: `main` (the service's loop) and the others by name."""
    found: dict[str, float] = {}
    main = os.getpid()
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:  # not Linux
        return found
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat") as stat:
                name, seconds = cpu_of_stat(stat.read())
        except (OSError, ValueError, IndexError):  # the thread ended meanwhile
            continue
        pool = "main" if int(tid) == main else POOL.sub("", name) or name
        found[pool] = found.get(pool, 0.0) + seconds
    return found


def own_use() -> CpuUse:
    """The CPU time this process has used so far, every thread's (ended ones too), and by pool."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    total, live = usage.ru_utime + usage.ru_stime, pools()
    # Threads that have ended (zenoh-python's callback threads end with the session) are only in the total.
    return CpuUse(total_s=total, pools={**live, "ended": max(0.0, total - sum(live.values()))},
                  cpus=sorted(available()))


def report_line() -> str:
    return PREFIX + msgspec.json.encode(own_use()).decode()


def from_output(text: str) -> CpuUse | None:
    """The CPU report in a service's stdout (None: it has none, e.g. it was killed)."""
    for line in reversed(text.splitlines()):
        if line.startswith(PREFIX):
            try:
                return msgspec.json.decode(line[len(PREFIX):], type=CpuUse)
            except (msgspec.DecodeError, msgspec.ValidationError):
                return None
    return None
