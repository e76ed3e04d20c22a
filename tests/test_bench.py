"""`ctm bench` as a user types it: every part's JSON keys, each figure beside its baseline from the
same invocation and a verdict. The figures themselves are the machine's (benchmarks, not tests):
what must hold is that each is measured (positive, consistent with its ratio) and the run behind
it went to its end."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.processes  # every test here runs `ctm bench` as a subprocess

CTM = [sys.executable, "-m", "ctm.cli", "bench", "--scenario", "paper-2link", "--json"]


def bench(*args: str) -> dict:
    run = subprocess.run([*CTM, *args], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


@pytest.mark.processes
def test_core_times_both_sides_against_the_bare_library_calls_of_a_tick() -> None:
    core = bench("--part", "core", "--seconds", "0.5")["core"]
    assert core["ticks"] == 500
    for figure in ("controller_us", "plant_us", "plant_bare_us"):
        assert 0 < core[figure]["p50"] <= core[figure]["p99"], figure
    assert core["plant_ratio"] == pytest.approx(core["plant_us"]["p50"] / core["plant_bare_us"]["p50"])
    assert core["auth_us"]["tag_and_check"] > 0 and "period" in core["verdict"]


@pytest.mark.realtime
def test_loop_runs_over_zenoh_to_its_end_beside_its_baseline() -> None:
    loop = bench("--part", "loop", "--seconds", "1")["loop"]
    assert loop["steps"] == 1000 and loop["outcome"] != "aborted" and 0 <= loop["gateway"]["missed"] <= 1000
    assert loop["gateway"]["max_consecutive_misses"] <= loop["gateway"]["missed"]
    assert loop["rtt_us"]["p50"] > 0 and loop["baseline_rtt_us"]["p50"] > 0
    assert set(loop["rss_mb"]) == {"plant", "controller", "recorder"}


def test_lockstep_gives_its_rate_and_each_services_cpu_per_tick_beside_the_inprocess_loops() -> None:
    lockstep = bench("--part", "lockstep", "--seconds", "1")["lockstep"]
    # ticks/s and CPU per tick are the long run's minus the short run's: on a loaded machine their
    # start-ups' noise can outweigh a 1 s difference, so only their consistency is held here.
    assert lockstep["bound_ticks_per_s"] > 0 and lockstep["inproc_ticks_per_s"] > 0
    assert lockstep["realtime_factor"] == pytest.approx(lockstep["ticks_per_s"] / 1000)
    assert lockstep["of_bound"] == pytest.approx(lockstep["ticks_per_s"] / lockstep["bound_ticks_per_s"])
    cpu, pools = lockstep["cpu_us_per_tick"], lockstep["cpu_pools_us_per_tick"]
    assert set(cpu) == {"plant", "controller", "recorder", "all"} and set(pools) == {"plant", "controller", "recorder"}
    assert cpu["all"] == pytest.approx(cpu["plant"] + cpu["controller"] + cpu["recorder"])
    assert all("main" in pools[name] for name in pools)  # each service's own loop, beside Zenoh's threads
    assert lockstep["inproc_cpu_us_per_tick"] > 0
    assert lockstep["cpu_ratio"] == pytest.approx(cpu["all"] / lockstep["inproc_cpu_us_per_tick"])
    assert "of CPU" in lockstep["verdict"]


@pytest.mark.parametrize("args, says", [
    (["--part", "speed"], "--part speed: one of core, loop, lockstep"),
    (["--on", "plant=a", "--part", "core"], "--on places the loop part only"),
    (["--connect", "tcp/127.0.0.1:7447"], "give --on"),
    (["--seconds", "0"], "at `$.duration`"),
    (["--set", "control.wc=nan"], "at `$.control.wc`"),
])
@pytest.mark.processes
def test_bad_input_is_one_line_and_exit_2(args: list[str], says: str) -> None:
    run = subprocess.run([*CTM, *args], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and says in run.stderr and "Traceback" not in run.stderr, run.stderr
