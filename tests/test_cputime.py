"""What a service says of its CPU time as it exits, and how its launcher reads it back."""

from __future__ import annotations

from ctm.common.result import CpuUse
from ctm.runtime.cputime import TICKS_PER_S, cpu_of_stat, from_output, own_use, report_line
from ctm.runtime.transport import LOCKSTEP_RUNTIME, size_runtime


def test_a_stat_line_gives_the_threads_name_and_its_user_and_system_time() -> None:
    # A name with a space and parentheses, as a thread may have: the fields count from the last ')'.
    line = "4242 (rx (a) 1) S 1 2 3 4 5 6 7 8 9 10 250 150 0 0 20 0 1 0 100 0 0"
    name, seconds = cpu_of_stat(line)
    assert name == "rx (a) 1" and seconds == 400 / TICKS_PER_S  # utime 250 + stime 150 clock ticks


def test_this_process_reports_its_main_thread_and_a_total_its_pools_add_up_to() -> None:
    sum(i * i for i in range(200_000))  # some CPU time of the main thread
    use = own_use()
    assert use.total_s > 0 and "main" in use.pools
    # What no live thread holds (threads that ended) is `ended`, so the pools hold at least the total.
    assert use.pools["ended"] >= 0 and sum(use.pools.values()) >= use.total_s - 1e-9


def test_the_launcher_reads_the_last_report_among_the_other_lines_and_none_where_there_is_none() -> None:
    earlier = CpuUse(total_s=1.0, pools={"main": 1.0})
    text = f"progress 1 10\n{report_line()}\nprogress 10 10\n"
    assert isinstance(from_output(text), CpuUse) and from_output(text) != earlier
    assert from_output("progress 1 10\n") is None and from_output("cpu {not json\n") is None


def test_only_lockstep_services_get_the_one_threaded_runtime_and_a_given_one_is_kept() -> None:
    env: dict[str, str] = {}
    size_runtime("realtime", env)
    assert env == {}
    size_runtime("lockstep", env)
    assert env == {"ZENOH_RUNTIME": LOCKSTEP_RUNTIME}
    given = {"ZENOH_RUNTIME": "(rx: (worker_threads: 2))"}
    size_runtime("lockstep", given)
    assert given == {"ZENOH_RUNTIME": "(rx: (worker_threads: 2))"}
