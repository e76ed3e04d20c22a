"""A run says how it went: every input checked before anything starts, and the outcome of every
run and log with its reason and exit code."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from ctm.common.loop import run_loop
from ctm.common.outcome import verdict
from ctm.common.scenario import Scenario, ScenarioError, load_scenario
from ctm.common.setup import robot_of, validate
from ctm.apps.launch import free_port
from ctm.runtime.log import LogError, read_log
from ctm.services.gateway.drives import open_drive
from test_services import write_key_file

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


def ctm(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ctm.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(("override", "named"), [
    ("duration=0", "`$.duration`"),
    ("duration=-1", "`$.duration`"),
    ("duration=0.0001", "must give between 1 and 1e+07 ticks"),
    ("clock.rate=0", "`$.clock.rate`"),
    ("control.wc=nan", "`$.control.wc`"),
    ("control.lpsi=inf", "Expected a finite number - at `$.control.lpsi`"),
    ("control.wo=[30.0, -30.0]", "`$.control.wo[1]`"),
    ("clock.delay=-1", "Expected `int` >= 0 - at `$.clock.delay`"),
    ("plant.substeps=0", "Expected `int` >= 1 - at `$.plant.substeps`"),
    ("initial.q=[nan, 0.0]", "Expected a finite number - at `$.initial.q[0]`"),
    ("gateway.torque_limit=-1", "Expected `float` >= 0.0 - at `$.gateway.torque_limit`"),
    ("gateway.watchdog_misses=0", "Expected `int` >= 1 - at `$.gateway.watchdog_misses`"),
    ("mismatch.viscous=[0.1, 0.2, 0.3]", "mismatch.viscous: expected 1 or 2 values"),
])
@pytest.mark.processes
def test_every_bad_input_is_one_line_and_exit_2_before_any_service_starts(override: str, named: str,
                                                                         tmp_path: Path) -> None:
    out = ctm("run", "paper-2link", "--set", override, "--out", str(tmp_path / "runs"))
    assert out.returncode == 2, out.stderr
    assert named in out.stderr and len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
    assert not (tmp_path / "runs").exists()  # nothing ran, nothing was written


@pytest.mark.processes
def test_an_unwritable_out_is_refused_before_any_service_starts(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    out = ctm("run", "paper-2link", "--set", "duration=0.1", "--out", str(blocker / "runs"))
    assert out.returncode == 2 and f"--out {blocker / 'runs'}: cannot write a log there" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("args", [["--wc", "-1"], ["--wo", "0"], ["--lpsi", "nan"], ["--rate", "inf"]])
@pytest.mark.processes
def test_gains_refuses_non_positive_bandwidths_as_invalid_input(args: list[str]) -> None:
    out = ctm("gains", *args)
    assert out.returncode == 2 and "invalid input" in out.stderr and "UNSTABLE" not in out.stdout


def leaves(struct: type, prefix: str = "") -> list[str]:
    """Every field path of a scenario table, tables inside it included."""
    paths = []
    for field in msgspec.structs.fields(struct):
        if isinstance(field.type, type) and issubclass(field.type, msgspec.Struct):
            paths += leaves(field.type, f"{prefix}{field.name}.")
        else:
            paths.append(prefix + field.name)
    return paths


LEAVES = leaves(Scenario)
NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6),
                    st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1.0]))


def toml(value: object) -> str:
    """A value as `--set` reads it (TOML), NaN and infinities included."""
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, list):
        return "[" + ", ".join(toml(v) for v in value) + "]"
    return json.dumps(value)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(path=st.sampled_from(LEAVES),
       value=st.one_of(NUMBERS, st.lists(NUMBERS, max_size=7), st.booleans(), st.text(max_size=8)))
@example(path="control.model", value="\x00")  # a name no file can have
def test_any_override_is_a_clean_error_or_a_scenario_that_runs(path: str, value: object) -> None:
    """Whatever a user sets, the loader and the checks give a ScenarioError naming the problem, or
    the scenario runs 50 ticks in process without an exception."""
    try:
        scenario = load_scenario("paper-2link", [f"{path}={toml(value)}"])
        validate(scenario)
        scenario = msgspec.structs.replace(scenario, duration=50 / scenario.clock.rate)
        run_loop(scenario, open_drive(scenario, robot_of(scenario).dof))
    except ScenarioError as err:
        assert str(err) and "\n" not in str(err).split(":\n")[0]


def test_outcomes_follow_the_closing_event_the_watchdog_and_the_thresholds() -> None:
    scenario = load_scenario("paper-2link")
    end = {"source": "plant", "kind": "end", "seq": 1000, "counts": {"missed": 5, "clamped": 1}}
    assert verdict(scenario, [end], 1000, 0.0, True).outcome == "ok"
    many = {**end, "counts": {"missed": 50}}
    assert verdict(scenario, [many], 1000, 0.0, True).reason.startswith("50 deadline misses in 1000 ticks (5.00 %")
    forged = {**end, "counts": {"forged": 3}}
    assert "0 Torques rejected and 3 forged" in verdict(scenario, [forged], 1000, 0.0, True).reason
    assert "another reference" in verdict(scenario, [end], 1000, 0.3, True).reason
    trip = {"source": "plant", "kind": "watchdog", "seq": 400, "detail": "20 consecutive misses"}
    tripped = verdict(scenario, [trip, {**end, "counts": {"watchdog": 1, "rearmed": 1}}], 1000, 0.0, True)
    assert (tripped.outcome, tripped.reason) == ("safe-state", "the watchdog tripped 1 times, re-armed 1 times "
                                                               "(first at tick 400: 20 consecutive misses)")
    aborted = {"source": "plant", "kind": "aborted", "seq": 25, "detail": "the controller of run r went away"}
    assert verdict(scenario, [aborted], 25, 0.0, True).reason == ("the plant aborted the run at tick 25: "
                                                                  "the controller of run r went away")
    assert "truncated after 7 ticks" in verdict(scenario, [], 7, 0.0, False).reason


def test_a_log_missing_ticks_is_never_ok_and_says_how_many() -> None:
    scenario = load_scenario("paper-2link", ["duration=2"])
    end = {"source": "plant", "kind": "end", "seq": 2000, "counts": {}}
    lagging = verdict(scenario, [end], 223, 0.0, True)
    assert (lagging.outcome, lagging.reason) == ("degraded", "the log holds 223 of the 2000 ticks the plant ran "
                                                             "(1777 missing: the recorder did not receive or keep them)")
    aborted = {"source": "plant", "kind": "aborted", "seq": 1500, "detail": "stopped by a signal"}
    assert verdict(scenario, [aborted], 223, 0.0, True).reason == (
        "the plant aborted the run at tick 1500: stopped by a signal (the log holds 223 of its ticks)")


def logged_ticks(mcap: Path, ticks: int, deadline: float) -> None:
    """Return once the log a recorder is writing holds `ticks` ticks (Lockstep's Batches of 50 reach
    it after the plant has gone on: on a loaded machine, hundreds of ticks after)."""
    while True:
        try:
            if read_log(mcap).trace.ticks >= ticks:
                return
        except (OSError, LogError):  # not yet written, or cut inside its open chunk
            pass
        assert time.monotonic() < deadline, f"the recorder logged fewer than {ticks} ticks in time"
        time.sleep(0.2)


@pytest.mark.processes
def test_a_router_killed_mid_run_is_called_the_link_in_the_log_and_the_services_messages(tmp_path: Path) -> None:
    """Through a router, all three services lose their links at once: they say it is the link, and
    the recorder's log says so too; `ctm evaluate` calls the run aborted, with that reason."""
    endpoint, key = f"tcp/127.0.0.1:{free_port()}", write_key_file(tmp_path, "cut")
    router = subprocess.Popen([sys.executable, str(DEPLOY / "router.py"), "--listen", endpoint],
                              stdout=subprocess.DEVNULL)
    mcap = tmp_path / "cut.mcap"
    extra = {"plant": ["--progress"], "recorder": ["--out", str(mcap)]}
    services = {name: subprocess.Popen([sys.executable, "-m", "ctm.services.serve", name, "paper-2link", "--run", "cut",
                                        "--set", "duration=60", "--config", str(DEPLOY / f"{name}.json5"),
                                        "--connect", endpoint, "--key-file", str(key), *extra.get(name, [])],
                                       stdout=subprocess.PIPE if name == "plant" else subprocess.DEVNULL,
                                       stderr=subprocess.PIPE, text=True)
                for name in ("plant", "controller", "recorder")}
    try:
        for line in services["plant"].stdout:  # the run is under way
            if line.startswith("progress") and int(line.split()[1]) > 400:
                break
        logged_ticks(mcap, 300, deadline=time.monotonic() + 60)  # a loaded recorder trails the plant
        router.send_signal(signal.SIGKILL)
        codes = {name: proc.wait(timeout=60) for name, proc in services.items()}
        errors = {name: proc.stderr.read() for name, proc in services.items()}
    finally:
        for proc in (router, *services.values()):
            if proc.poll() is None:
                proc.kill()
    assert codes["plant"] == 1 and "lost every Zenoh link" in errors["plant"], errors
    assert codes["recorder"] == 1 and "lost every Zenoh link" in errors["recorder"], errors
    log = read_log(mcap)
    # What the recorder had written before the cut stays in its log.
    assert log.complete and log.trace.ticks >= 300
    noted = [e for e in log.events if e["source"] == "recorder" and e["kind"] == "aborted"]
    assert noted and "lost every Zenoh link" in noted[0]["detail"]
    evaluated = ctm("evaluate", str(mcap), "--json")
    result = json.loads(evaluated.stdout)
    assert evaluated.returncode == 3 and result["outcome"] == "aborted" and "lost every Zenoh link" in result["reason"]
