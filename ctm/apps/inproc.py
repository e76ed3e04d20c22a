"""`ctm run --inproc`: the scenario's drive and the controller in this process, no Zenoh.

The reference for every other run: a lockstep run over Zenoh must equal it to 1e-9.
"""

from __future__ import annotations

from ctm.common.drive import capabilities
from ctm.common.loop import Sink, run_loop
from ctm.common.scenario import Scenario
from ctm.common.setup import robot_of
from ctm.common.trace import Trace
from ctm.services.gateway.drives import DriveError, drive_class, open_drive


def run_inproc(scenario: Scenario, sink: Sink | None = None) -> Trace:
    """Run `scenario` in process; `sink` sees every message as the services would publish it."""
    name = scenario.plant.drive
    if not capabilities(drive_class(name))["lockstep"]:
        raise DriveError(f"drive {name} cannot step, so it cannot run in process: drop --inproc")
    return run_loop(scenario, open_drive(scenario, robot_of(scenario).dof), sink)
