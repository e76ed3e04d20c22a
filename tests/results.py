"""Run results made by hand, for the tests of what reads them (tables, reports, the reproduction)."""

from __future__ import annotations

from ctm.common.result import GatewayCounts, RunResult


def a_result(**fields: object) -> RunResult:
    """A lockstep PM result of one joint with zero figures, but for `fields`."""
    base: dict[str, object] = dict(scenario="s", method="PM", mode="lockstep", steps=1, rms_tracking_error=[0.0],
                                   steady_state_error=[0.0], max_tracking_error=[0.0],
                                   rms_velocity_estimation_error=None, rms_torque=[0.0], gateway=GatewayCounts(),
                                   outcome="ok", reason="", closing=None)
    return RunResult(**(base | fields))
