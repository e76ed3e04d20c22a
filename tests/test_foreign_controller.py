"""docs/distributed.md is enough to write a controller: tests/foreign_controller.py, which imports
nothing of ctm, takes the controller's place in a lockstep run of ctm's plant and recorder, and
every one of its Torques is applied as it sent it and logged as the run's."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ctm.common.scenario import load_scenario
from ctm.runtime.log import read_log
from test_services import plant_and_recorder

FOREIGN = Path(__file__).resolve().parent / "foreign_controller.py"
RUN = "foreign"


@pytest.mark.processes
def test_a_controller_written_from_the_docs_alone_runs_with_ctms_plant_and_recorder(tmp_path: Path) -> None:
    scenario = load_scenario("paper-2link", ["duration=2"])
    services, endpoint, mcap, key_file = plant_and_recorder(tmp_path, scenario, RUN, 60.0)
    try:
        foreign = subprocess.run([sys.executable, str(FOREIGN), "--connect", endpoint, "--key-file", str(key_file)],
                                 capture_output=True, text=True, timeout=300)
        codes = {name: proc.wait(timeout=60) for name, proc in services.procs.items()}
    finally:
        services.stop()
    assert foreign.returncode == 0, foreign.stderr
    assert codes == {"plant": 0, "recorder": 0}, services.stderr["plant"].read_text()
    evaluated = subprocess.run([sys.executable, "-m", "ctm.cli", "evaluate", str(mcap), "--json"],
                               capture_output=True, text=True, timeout=120)
    result = json.loads(evaluated.stdout)
    assert evaluated.returncode == 0 and result["outcome"] == "ok", evaluated.stderr
    log = read_log(mcap)
    assert log.complete and log.counts["torque"] == log.counts["telemetry"] == scenario.steps
    gateway = result["gateway"]
    assert gateway["forged"] == gateway["rejected"] == gateway["replayed"] == gateway["missed"] == 0
    # Each State after the first says the plant applied the Torque of the tick before, as sent or
    # within the gateway's limits: the foreign controller drove the arm.
    states = log.states[1:]
    assert [s.applied_seq for s in states] == list(range(scenario.steps - 1))
    assert {s.applied_as for s in states} <= {"command", "clamped"} and "command" in {s.applied_as for s in states}
    # It tracked the scenario's reference (ctm scores against the one it recomputes from the scenario,
    # and an outcome of ok says the Telemetry's q_d is that one), if loosely: a PD law without a model.
    assert max(result["rms_tracking_error"]) < 0.2, result["rms_tracking_error"]
