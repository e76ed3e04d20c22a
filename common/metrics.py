"""Metrics of a run, from its trace alone.

- RMS tracking error: sqrt(mean((q_d − q)²)) over the whole run, per joint [rad].
- Steady-state error: mean |q_d − q| over the last `steady_window` seconds [rad] (the paper does
  not define its Table IV; this is the usual reading, with the window a scenario field).
- Max error: max |q_d − q| [rad].
- RMS velocity-estimation error: sqrt(mean((q̇ − v̂)²)) against the simulator's truth [rad/s];
  for CV, v̂ is the tachometer reading, so this is its noise.
- RMS torque [N·m]; for realtime runs the round trip p50/p99/max [µs] and deadline misses.
- What the gateway counted (from the plant's end Event): deadline misses, rejected and clamped
  torques, watchdog trips, torques that came too late to be used, and ticks the realtime plant
  itself started more than half a period late (overruns: it could not keep the clock).
"""

from __future__ import annotations

import numpy as np

from common.trace import Trace


def rms(x: np.ndarray) -> list[float]:
    return np.sqrt(np.mean(x**2, axis=0)).tolist()


GATEWAY_COUNTS = ("missed", "rejected", "clamped", "watchdog", "rearmed", "late", "overrun")


def gateway_counts(trace: Trace) -> dict[str, int]:
    """The plant's final counts; a log cut before its end Event falls back to the last State's misses."""
    ends = [e for e in trace.events if e.get("kind") == "end" and e.get("source") == "plant"]
    counts = ends[-1].get("counts", {}) if ends else {"missed": trace.misses}
    return {key: int(counts.get(key, 0)) for key in GATEWAY_COUNTS}


def evaluate(trace: Trace, steady_window: float | None = None) -> dict:
    window = trace.scenario.steady_window if steady_window is None else steady_window
    error = trace.q_d - trace.q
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
    measured = trace.rtt_us[np.isfinite(trace.rtt_us)]
    if trace.scenario.clock.mode == "realtime" and measured.size:
        p50, p99 = np.percentile(measured, [50, 99])
        result["rtt_us"] = {"p50": float(p50), "p99": float(p99), "max": float(measured.max())}
    return result
