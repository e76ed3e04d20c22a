"""Metrics of a run, from its trace alone.

Tracking is scored against the reference recomputed from the scenario, not the q_d the controller
reports in its Telemetry (a log whose Telemetry departs from it is flagged, and `degraded`).

- RMS tracking error: sqrt(mean((q_d − q)²)) over the whole run, per joint [rad].
- Steady-state error: mean |q_d − q| over the last `steady_window` seconds [rad] (the paper does
  not define its Table IV; this is the usual reading, with the window a scenario field).
- Max error: max |q_d − q| [rad].
- RMS velocity-estimation error: sqrt(mean((q̇ − v̂)²)) against the simulator's truth [rad/s];
  for CV, v̂ is the tachometer reading, so this is its noise.
- RMS torque [N·m]; for realtime runs the round trip p50/p99/max [µs] and deadline misses.
- What the gateway counted (from the plant's end or aborted Event): deadline misses and the
  longest streak of them, rejected, forged and clamped torques, watchdog trips and re-arms,
  torques that came too late to be used, and ticks the realtime plant itself started more than
  half a period late (overruns: it could not keep the clock).
- The outcome (ok, degraded, safe-state, aborted) and its reason (common/outcome.py).
- Where the controller ran on an identified model (`control.model`), which: its robot and source run.
"""

from __future__ import annotations

import numpy as np

from ctm.common.outcome import closing_event, verdict
from ctm.common.result import Closing, Departure, GatewayCounts, ModelUsed, RoundTrip, RunResult
from ctm.common.trace import Trace


def rms(x: np.ndarray) -> list[float]:
    return np.sqrt(np.mean(x**2, axis=0)).tolist()


def gateway_counts(trace: Trace) -> GatewayCounts:
    """The plant's final counts, from its end or aborted Event; a log cut before either falls back
    to the last State's misses."""
    closing = closing_event(trace.events)
    counts = closing.get("counts", {}) if closing else {"missed": trace.misses}
    return GatewayCounts(**{key: int(counts.get(key, 0)) for key in GatewayCounts.__struct_fields__})


def scenario_reference(trace: Trace) -> np.ndarray:
    """q_d at every tick of the trace, recomputed from the scenario: what the run had to track,
    whatever the controller says it tracked."""
    from ctm.common.setup import reference_of, robot_of  # the robot model: loaded by an evaluation, not by `ctm`

    reference = reference_of(trace.scenario, robot_of(trace.scenario))
    return reference.table(trace.t)[0]


def no_ticks(trace: Trace, complete: bool) -> RunResult:
    """A run that ended before its first tick had its Telemetry: no figure (NaN), its outcome and why."""
    nan = [float("nan")] * trace.q.shape[1]
    ruling = verdict(trace.scenario, trace.events, 0, 0.0, complete)
    scenario = trace.scenario
    return RunResult(scenario=scenario.name, method=scenario.control.method, mode=scenario.clock.mode, steps=0,
                     rms_tracking_error=nan, steady_state_error=nan, max_tracking_error=nan,
                     rms_velocity_estimation_error=nan, rms_torque=nan, gateway=gateway_counts(trace),
                     outcome=ruling.outcome, reason=ruling.reason, closing=closing_of(trace))


def closing_of(trace: Trace) -> Closing | None:
    closing = closing_event(trace.events)
    return None if closing is None else Closing(kind=closing["kind"], seq=closing.get("seq"), detail=closing.get("detail"))


def mismatch(trace: Trace) -> str:
    """Why the scenario a log's metadata holds cannot be the one its messages were made with ("" if
    it can): the joints, the period, or the ticks of the plant's end Event differ."""
    from ctm.common.setup import robot_of

    scenario = trace.scenario
    dof = robot_of(scenario).dof
    if trace.q.shape[1] != dof:
        return (f"the scenario says robot {scenario.robot} with {dof} joints, the messages have {trace.q.shape[1]}: "
                "the metadata was edited, or is another run's")
    if not np.allclose(trace.t, trace.seq * scenario.period, rtol=0.0, atol=1e-9):
        tick = int(trace.seq[np.argmax(np.abs(trace.t - trace.seq * scenario.period))])
        return (f"the scenario's period is {scenario.period:g} s, but tick {tick} of the messages is at "
                f"t = {trace.t[trace.seq == tick][0]:g} s: the metadata was edited, or is another run's")
    closing = closing_event(trace.events)
    if closing is not None and closing.get("kind") == "end" and closing.get("seq") != scenario.steps:
        return (f"the plant's end Event counts {closing.get('seq')} ticks, the scenario has {scenario.steps}: the "
                "metadata was edited, or is another run's")
    return ""


def evaluate(trace: Trace, steady_window: float | None = None, complete: bool = True) -> RunResult:
    """The metrics of a run, scored against the scenario's reference, with its outcome (a log that
    is not `complete` was cut short)."""
    if not trace.ticks:
        return no_ticks(trace, complete)
    scenario = trace.scenario
    window = scenario.steady_window if steady_window is None else steady_window
    q_d = scenario_reference(trace)
    error = q_d - trace.q
    departure = np.abs(trace.q_d - q_d)
    steady = trace.t >= trace.t[-1] - window + 1e-12
    ruling = verdict(scenario, trace.events, trace.ticks, float(departure.max()), complete)
    return RunResult(
        scenario=scenario.name, method=scenario.control.method, mode=scenario.clock.mode, steps=int(trace.ticks),
        rms_tracking_error=rms(error),
        steady_state_error=np.mean(np.abs(error[steady]), axis=0).tolist(),
        max_tracking_error=np.max(np.abs(error), axis=0).tolist(),
        rms_velocity_estimation_error=None if trace.dq is None else rms(trace.dq - trace.dq_hat),
        rms_torque=rms(trace.tau),
        absent={} if trace.dq is not None else {"rms_velocity_estimation_error": (
            f"no ground truth: drive {scenario.plant.drive} is not a simulator, so the log has no true "
            "velocity to compare the estimate with (tracking errors use the measured q)")},
        gateway=gateway_counts(trace),
        reference_departure=departure_of(departure, trace.seq),
        outcome=ruling.outcome, reason=ruling.reason,
        closing=closing_of(trace),
        rtt_us=round_trip(trace) if scenario.clock.mode == "realtime" else None,
        model=None if (model := scenario.control.model) is None else ModelUsed(
            robot=model.robot, source=model.source, condition=model.condition))


def departure_of(departure: np.ndarray, seq: np.ndarray) -> Departure | None:
    if departure.max() <= 1e-9:
        return None
    worst = int(np.argmax(departure.max(axis=1)))
    return Departure(max_rad=float(departure.max()), tick=int(seq[worst]))


def round_trip(trace: Trace) -> RoundTrip | None:
    measured = trace.rtt_us[np.isfinite(trace.rtt_us)]
    if not measured.size:
        return None
    p50, p99 = np.percentile(measured, [50, 99])
    return RoundTrip(p50=float(p50), p99=float(p99), max=float(measured.max()))
