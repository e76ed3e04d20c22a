"""Drives behind the gateway runtime: the docs' example as written, the registry, and what is refused."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ctm.common.messages import CODECS, Event
from ctm.common.scenario import load_scenario
from ctm.runtime.log import LogWriter, read_log
from ctm.runtime.runkey import write_key
from ctm.services.gateway.drives import DriveError, check, drive_class, listing
from ctm.services.recorder.service import Recording
from loaded import LOADED, RATE_HZ, sets

ROOT = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent


def ctm(*args: str, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    """`ctm …` as a user types it, with this directory's test drives importable."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "ctm.cli", *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=timeout)


def ran_to_its_end(out: subprocess.CompletedProcess) -> dict:
    """The metrics of a `ctm run --json` that went to its end: `ok`, or `degraded` (exit 3) where a
    loaded machine missed more deadlines than a run may, or a toy drive made the gateway clamp."""
    result = json.loads(out.stdout)
    assert result["outcome"] in ("ok", "degraded"), result["reason"]
    assert out.returncode == (0 if result["outcome"] == "ok" else 3), out.stderr
    return result


def first_python_block(page: Path) -> str:
    return re.search(r"```python\n(.*?)```", page.read_text(), re.S).group(1)


@pytest.mark.processes
@pytest.mark.realtime
def test_the_docs_example_drive_runs_a_realtime_run_as_written(tmp_path: Path) -> None:
    """docs/drives.md's first code block, copied into a module outside the project, drives a 3 s
    realtime paper-2link; `ctm evaluate` reads its log and says why there is no velocity error."""
    (tmp_path / "toyarm.py").write_text(first_python_block(ROOT / "docs" / "drives.md"))
    assert len(first_python_block(ROOT / "docs" / "drives.md").splitlines()) < 60
    run = ctm("run", "paper-2link", "--mode", "realtime", *sets("duration=3", *LOADED), "--drive", "toyarm:ToyArm",
              "--out", str(tmp_path / "runs"), "--json", cwd=tmp_path)
    result = ran_to_its_end(run)
    log = read_log(Path(result["mcap"]))
    steps = 3 * RATE_HZ
    assert log.complete and log.counts["truth"] == 0 and log.trace.ticks >= 0.95 * steps  # realtime may drop a few
    start = next(e for e in log.events if e["kind"] == "start")
    assert start["channels"] == ["state", "torque", "telemetry"]
    # The toy arm is the controller's own nominal model without a disturbance: it tracks closely.
    assert max(result["steady_state_error"]) < 0.01
    evaluated = ctm("evaluate", result["mcap"], "--json")
    metrics = ran_to_its_end(evaluated)
    assert metrics["rms_velocity_estimation_error"] is None
    assert "no ground truth" in metrics["absent"]["rms_velocity_estimation_error"]
    assert "no ground truth" in ctm("evaluate", result["mcap"]).stdout


def test_a_recorder_finishes_a_run_without_truth_once_its_announced_channels_are_in(tmp_path: Path) -> None:
    writer = LogWriter(tmp_path / "r.mcap", load_scenario("paper-2link"), "r")
    recording = Recording(writer, None)
    recording.write(("event", b"", 0, True))  # undecodable: logged as the recorder's rejection, not fatal
    start = Event(t=0.0, source="plant", kind="start", wall_ns=1, channels=["state", "torque", "telemetry"])
    end = Event(t=0.0, source="plant", kind="end", seq=0)
    recording.write(("event", CODECS["event"].encode(start), 0, True))
    recording.write(("event", CODECS["event"].encode(end), 0, True))
    assert recording.finished() and recording.time_left() > 1.0  # done at once, not after the grace time
    writer.close()


@pytest.mark.processes
def test_ctm_drives_lists_the_simulators_and_the_cia402_drive() -> None:
    out = ctm("drives", "--json")
    assert out.returncode == 0, out.stderr
    drives = {d["name"]: d for d in json.loads(out.stdout)}
    assert {"pinocchio", "mujoco", "cia402"} <= set(drives)
    for name in ("pinocchio", "mujoco"):
        assert drives[name]["lockstep"] and drives[name]["velocity"] and drives[name]["truth"]
    assert drives["cia402"]["lockstep"] is False and drives["cia402"]["truth"] is False
    assert {d["name"] for d in listing()} == set(drives)


@pytest.mark.parametrize(("drive", "message"), [
    ("warp", "unknown drive 'warp': registered drives are cia402, mujoco, pinocchio"),
    ("toy_drives:NoHold", "toy_drives:NoHold does not implement the drive interface: missing hold()"),
    ("toy_drives:Nowhere", "cannot load drive 'toy_drives:Nowhere'"),
    ("no_such_module:Drive", "cannot load drive 'no_such_module:Drive'"),
])
@pytest.mark.processes
def test_a_drive_that_cannot_be_used_is_one_line_before_anything_starts(drive: str, message: str,
                                                                          tmp_path: Path) -> None:
    out = ctm("run", "paper-2link", "--mode", "realtime", "--drive", drive, "--out", str(tmp_path))
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.processes
def test_what_a_drive_cannot_do_is_refused_naming_the_drive_and_the_method(tmp_path: Path) -> None:
    cv = ctm("run", "paper-2link", "--mode", "realtime", "--method", "CV", "--drive", "toy_drives:StillArm")
    assert cv.returncode == 2 and "method CV needs measured velocities and drive toy_drives:StillArm" in cv.stderr
    lockstep = ctm("run", "paper-2link", "--drive", "toy_drives:StillArm")
    assert lockstep.returncode == 2 and "drive toy_drives:StillArm cannot step in lockstep" in lockstep.stderr
    inproc = ctm("run", "paper-2link", "--inproc", "--mode", "realtime", "--drive", "toy_drives:StillArm")
    assert inproc.returncode == 2 and "cannot run in process" in inproc.stderr
    sys.path.insert(0, str(TESTS))
    with pytest.raises(DriveError, match="method CV"):
        check(load_scenario("paper-2link", ["control.method=CV", "clock.mode=realtime",
                                            "plant.drive=toy_drives:StillArm"]))
    assert drive_class("toy_drives:StillArm").owns_clock is False


@pytest.mark.processes
def test_a_plant_whose_drive_has_other_joints_refuses_before_tick_0(tmp_path: Path) -> None:
    write_key(tmp_path / "run.key", "three")
    out = ctm("serve", "plant", "paper-2link", "--run", "three", "--set", "clock.mode=realtime",
              "--drive", "toy_drives:ThreeJoints", "--peer-timeout", "1", "--key-file", str(tmp_path / "run.key"))
    assert out.returncode == 2
    assert "drive toy_drives:ThreeJoints has 3 joints and 3 torque limits; the scenario's robot two-link has 2" in out.stderr


@pytest.mark.realtime
@pytest.mark.processes
def test_a_drive_that_raises_aborts_the_run_naming_the_drive_and_the_method(tmp_path: Path) -> None:
    # At a rate a loaded machine holds, with a patient watchdog: the drive's failure, not a watchdog
    # trip before it (as at 1 kHz on a fresh clone's run once), is what the run must end on.
    out = ctm("run", "paper-2link", "--mode", "realtime", *sets("duration=2", *LOADED), "--drive", "toy_drives:Faulty",
              "--out", str(tmp_path))
    # The log is there and says the run was aborted, and why: the drive, the method and the error.
    assert out.returncode == 3 and "outcome: aborted" in out.stdout
    assert "drive toy_drives:Faulty: write() raised ConnectionError: bus off" in out.stdout
    log = read_log(next(tmp_path.glob("*.mcap")))
    aborted = [e for e in log.events if e["kind"] == "aborted"]
    assert len(aborted) == 1 and "write() raised ConnectionError: bus off" in aborted[0]["detail"]
    assert aborted[0]["seq"] == 199 and log.trace.ticks <= 200  # the 200th write is tick 199's


@pytest.mark.processes
@pytest.mark.realtime
def test_a_drive_that_owns_the_clock_sets_the_pace(tmp_path: Path) -> None:
    out = ctm("run", "paper-2link", "--mode", "realtime", "--set", "duration=1", "--drive", "toy_drives:Clocked",
              "--out", str(tmp_path), "--json")
    result = ran_to_its_end(out)
    log = read_log(Path(result["mcap"]))
    assert log.complete and log.trace.ticks >= 990
    end = next(e for e in log.events if e["kind"] == "end")
    assert end["seq"] == 1000 and end["counts"].get("overrun", 0) == 0  # no wall clock of its own to overrun
    # Round trips are measured against the drive's cycles (not all: a loaded machine's Torques come late).
    assert np.isfinite(log.trace.rtt_us).sum() > 500
