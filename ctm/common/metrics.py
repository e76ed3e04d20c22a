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
"""

from __future__ import annotations

import numpy as np

from ctm.common.outcome import closing_event, verdict
from ctm.common.trace import Trace


def rms(x: np.ndarray) -> list[float]:
    return np.sqrt(np.mean(x**2, axis=0)).tolist()


GATEWAY_COUNTS = ("missed", "max_consecutive_misses", "rejected", "forged", "replayed", "clamped", "watchdog",
                  "rearmed", "late", "overrun")


def gateway_counts(trace: Trace) -> dict[str, int]:
    """The plant's final counts, from its end or aborted Event; a log cut before either falls back
    to the last State's misses."""
    closing = closing_event(trace.events)
    counts = closing.get("counts", {}) if closing else {"missed": trace.misses}
    return {key: int(counts.get(key, 0)) for key in GATEWAY_COUNTS}


def scenario_reference(trace: Trace) -> np.ndarray:
    """q_d at every tick of the trace, recomputed from the scenario: what the run had to track,
    whatever the controller says it tracked."""
    from ctm.common.setup import reference_of, robot_of  # the robot model: loaded by an evaluation, not by `ctm`

    reference = reference_of(trace.scenario, robot_of(trace.scenario))
    return reference.table(trace.t)[0]


def no_ticks(trace: Trace, complete: bool) -> dict:
    """A run that ended before its first tick had its Telemetry: no figure (NaN), its outcome and why."""
    nan = [float("nan")] * trace.q.shape[1]
    ruling = verdict(trace.scenario, trace.events, 0, 0.0, complete)
    closing = closing_event(trace.events)
    counts = gateway_counts(trace)
    return {"scenario": trace.scenario.name, "method": trace.scenario.control.method, "mode": trace.scenario.clock.mode,
            "steps": 0, **{metric: nan for metric in ("rms_tracking_error", "steady_state_error", "max_tracking_error",
                                                      "rms_velocity_estimation_error", "rms_torque")},
            "gateway": counts, "deadline_misses": counts["missed"], "watchdog_trips": counts["watchdog"],
            "max_consecutive_misses": counts["max_consecutive_misses"], "outcome": ruling.outcome,
            "reason": ruling.reason,
            "closing": None if closing is None else {key: closing.get(key) for key in ("kind", "seq", "detail")}}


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


def evaluate(trace: Trace, steady_window: float | None = None, complete: bool = True) -> dict:
    """The metrics of a run, scored against the scenario's reference, with its outcome (a log that
    is not `complete` was cut short)."""
    if not trace.ticks:
        return no_ticks(trace, complete)
    window = trace.scenario.steady_window if steady_window is None else steady_window
    q_d = scenario_reference(trace)
    error = q_d - trace.q
    departure = np.abs(trace.q_d - q_d)
    steady = trace.t >= trace.t[-1] - window + 1e-12
    result = {
        "scenario": trace.scenario.name,
        "method": trace.scenario.control.method,
        "mode": trace.scenario.clock.mode,
        "steps": int(trace.ticks),
        "rms_tracking_error": rms(error),
        "steady_state_error": np.mean(np.abs(error[steady]), axis=0).tolist(),
        "max_tracking_error": np.max(np.abs(error), axis=0).tolist(),
        "rms_velocity_estimation_error": None if trace.dq is None else rms(trace.dq - trace.dq_hat),
        "rms_torque": rms(trace.tau),
    }
    if trace.dq is None:
        result["absent"] = {"rms_velocity_estimation_error": (
            f"no ground truth: drive {trace.scenario.plant.drive} is not a simulator, so the log has no true "
            "velocity to compare the estimate with (tracking errors use the measured q)")}
    result["gateway"] = gateway_counts(trace)
    result["deadline_misses"] = result["gateway"]["missed"]
    result["watchdog_trips"] = result["gateway"]["watchdog"]
    result["max_consecutive_misses"] = result["gateway"]["max_consecutive_misses"]
    if departure.max() > 1e-9:
        worst = int(np.argmax(departure.max(axis=1)))
        result["reference_departure"] = {"max_rad": float(departure.max()), "tick": int(trace.seq[worst])}
    ruling = verdict(trace.scenario, trace.events, trace.ticks, float(departure.max()), complete)
    closing = closing_event(trace.events)
    result |= {"outcome": ruling.outcome, "reason": ruling.reason,
               "closing": None if closing is None else {key: closing.get(key) for key in ("kind", "seq", "detail")}}
    measured = trace.rtt_us[np.isfinite(trace.rtt_us)]
    if trace.scenario.clock.mode == "realtime" and measured.size:
        p50, p99 = np.percentile(measured, [50, 99])
        result["rtt_us"] = {"p50": float(p50), "p99": float(p99), "max": float(measured.max())}
    return result
