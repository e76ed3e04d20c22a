"""How a run went, from its log alone: `ok`, `degraded`, `safe-state` or `aborted`, with the reason.

- aborted: the plant's `aborted` Event (a peer, the link or the drive was lost, or a signal
  stopped it), or no closing Event at all (the recorder stopped first, the log is truncated);
- safe-state: the watchdog tripped (even if the run was re-armed afterwards);
- degraded: the run went to its end, but the log holds fewer ticks than the plant's end Event
  counts (the recorder lost some: the count says how many), or its deadline misses or clamped
  Torques per tick, or its rejected and forged Torques, are above the scenario's `[outcome]`
  thresholds, or the controller tracked another reference than the scenario's;
- ok: none of these.
"""

from __future__ import annotations

from dataclasses import dataclass

from ctm.common.scenario import Scenario

OUTCOMES = ("ok", "degraded", "safe-state", "aborted")


@dataclass(frozen=True)
class Verdict:
    outcome: str
    reason: str


def closing_event(events: list[dict]) -> dict | None:
    """The plant's `end` or `aborted` Event, if the log has one."""
    closing = [e for e in events if e.get("source") == "plant" and e.get("kind") in ("end", "aborted")]
    return closing[-1] if closing else None


def verdict(scenario: Scenario, events: list[dict], ticks_logged: int, departure: float, complete: bool) -> Verdict:
    """The outcome of a run from its Events, the ticks in its log and how far the controller's
    reference departed from the scenario's [rad]."""
    closing = closing_event(events)
    if closing is None or closing["kind"] == "aborted":
        return Verdict("aborted", aborted_reason(closing, events, ticks_logged, complete))
    counts, ticks = closing.get("counts", {}), max(1, closing.get("seq", ticks_logged))
    if counts.get("watchdog", 0):
        trip = next((e for e in events if e.get("kind") == "watchdog"), {})
        rearmed = f", re-armed {counts['rearmed']} times" if counts.get("rearmed") else ""
        return Verdict("safe-state", f"the watchdog tripped {counts['watchdog']} times{rearmed} (first at tick "
                                     f"{trip.get('seq', '?')}: {trip.get('detail', '')})")
    limits = scenario.outcome
    reasons = []
    if ticks_logged < ticks:
        reasons.append(f"the log holds {ticks_logged} of the {ticks} ticks the plant ran ({ticks - ticks_logged} "
                       "missing: the recorder did not receive or keep them)")
    if counts.get("missed", 0) / ticks > limits.max_miss_share:
        reasons.append(f"{counts['missed']} deadline misses in {ticks} ticks ({100 * counts['missed'] / ticks:.2f} %, "
                       f"above outcome.max_miss_share = {100 * limits.max_miss_share:g} %)")
    if counts.get("clamped", 0) / ticks > limits.max_clamp_share:
        reasons.append(f"{counts['clamped']} Torques clamped in {ticks} ticks (above outcome.max_clamp_share = "
                       f"{100 * limits.max_clamp_share:g} %)")
    refused = counts.get("rejected", 0) + counts.get("forged", 0)
    if refused > limits.max_rejected:
        reasons.append(f"{counts.get('rejected', 0)} Torques rejected and {counts.get('forged', 0)} forged (above "
                       f"outcome.max_rejected = {limits.max_rejected})")
    if departure > 1e-9:
        reasons.append(f"the controller tracked another reference: its q_d departs from the scenario's by up to "
                       f"{departure:.3g} rad")
    return Verdict("degraded", "; ".join(reasons)) if reasons else Verdict("ok", "")


def aborted_reason(closing: dict | None, events: list[dict], ticks_logged: int, complete: bool) -> str:
    if closing is not None:
        held = f" (the log holds {ticks_logged} of its ticks)" if ticks_logged < closing.get("seq", 0) else ""
        return f"the plant aborted the run at tick {closing.get('seq')}: {closing.get('detail', '')}{held}"
    noted = [e for e in events if e.get("source") == "recorder" and e.get("kind") == "aborted"]
    if noted:
        return f"the recorder finalised the log before the plant ended the run: {noted[-1].get('detail', '')}"
    if not complete:
        return f"the log is truncated after {ticks_logged} ticks: the recorder did not finish it"
    return f"the log ends after {ticks_logged} ticks without the plant's end Event"
