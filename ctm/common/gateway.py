"""The gateway contract, as a pure state machine: what a plant does with the torques it is sent.

Every drive runs behind it: check every Torque (length, finite values, sequence), clamp to
per-joint torque limits and a torque-rate limit, hold the last torque on a deadline miss, and trip
a watchdog into the safe state after too many consecutive misses or too long without a valid
torque. It stays safe until re-armed; what the safe state is (a hold, a brake) is the drive's
business. It never raises on bad input; it counts it.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ctm.common.messages import AppliedAs, Torque


@dataclass(frozen=True)
class Limits:
    torque: np.ndarray  # |τ_j| ≤ torque[j] [N·m]
    rate: float  # |Δτ_j| ≤ rate · T [N·m/s]; 0 disables
    watchdog_misses: int
    watchdog_timeout: float  # [s]

    def clamp(self, tau: np.ndarray, held: np.ndarray, period: float) -> np.ndarray:
        """`tau` within the torque limits and within rate · period of the torque `held` until now.
        (np.minimum/np.maximum: np.clip costs ten times as much on six joints.)"""
        clamped = np.minimum(np.maximum(tau, -self.torque), self.torque)
        if self.rate > 0.0:
            step = self.rate * period
            clamped = np.minimum(np.maximum(clamped, held - step), held + step)
        return clamped


@dataclass
class Decision:
    """What the drive does over the coming tick, and what to report about it.

    `tau` is the torque to write, or None while the gateway is safe (the drive holds); `seq` the
    Torque it comes from (−1: none) and `applied_as` how it came about (see State.applied_as)."""

    tau: np.ndarray | None
    seq: int
    applied_as: AppliedAs
    events: list[tuple[str, str]] = field(default_factory=list)  # (kind, detail)

    @property
    def safe(self) -> bool:
        return self.tau is None


class Gateway:
    def __init__(self, limits: Limits, period: float, initial_tau: np.ndarray) -> None:
        self.limits = limits
        self.period = period
        self.held = np.array(initial_tau, dtype=float)  # what the drive applies now, the rate limit's start
        self.held_seq = -1
        self.counts: Counter[str] = Counter()
        self.consecutive_misses = 0
        self.since_valid = 0.0
        self.safe = False

    def check(self, torque: Torque, expected_seq: int) -> str | None:
        """Why `torque` must be rejected, or None if it is acceptable."""
        if torque.seq != expected_seq:
            return f"seq {torque.seq} where {expected_seq} was due"
        if len(torque.tau) != self.held.size:
            return f"{len(torque.tau)} torques for {self.held.size} joints"
        if not all(map(math.isfinite, torque.tau)):
            return "non-finite torque"
        return None

    def reject(self, reason: str) -> tuple[str, str]:
        self.counts["rejected"] += 1
        return ("rejected", reason)

    def forged(self, what: str) -> list[tuple[str, str]]:
        """A Torque without the run's authenticator: counted, never applied; reported the first time."""
        self.counts["forged"] += 1
        if self.counts["forged"] > 1:
            return []
        return [("forged", f"{what} without the run's authenticator: never applied (any more are counted)")]

    def initial(self) -> Decision:
        """Before the first Torque is due: hold the initial torque."""
        return Decision(self.held.copy(), -1, "initial")

    def decide(self, torque: Torque | None, expected_seq: int) -> Decision:
        """What the drive does over the coming tick, given the command that is due (None: nothing arrived)."""
        events: list[tuple[str, str]] = []
        reason = None if torque is None else self.check(torque, expected_seq)
        if torque is not None and reason is not None:
            events.append(self.reject(reason))
        if torque is not None and reason is None:
            self.consecutive_misses, self.since_valid = 0, 0.0
            applied_as = "safe" if self.safe else self._take(torque)
        else:
            self.consecutive_misses += 1
            self.counts["max_consecutive_misses"] = max(self.counts["max_consecutive_misses"], self.consecutive_misses)
            self.since_valid += self.period
            self.counts["missed"] += 1
            applied_as = "safe" if self.safe else "held"
        if not self.safe and self._watchdog_trips():
            self.safe, applied_as = True, "safe"
            self.counts["watchdog"] += 1
            events.append(("watchdog", f"{self.consecutive_misses} consecutive misses, "
                                       f"{self.since_valid * 1e3:.0f} ms without a valid torque: safe state"))
        if self.safe:
            return Decision(None, -1, "safe", events)
        return Decision(self.held.copy(), self.held_seq, applied_as, events)

    def _take(self, torque: Torque) -> AppliedAs:
        tau = np.asarray(torque.tau, dtype=float)
        self.held = self.limits.clamp(tau, self.held, self.period)
        self.held_seq = torque.seq
        if (self.held == tau).all():
            return "command"
        self.counts["clamped"] += 1
        return "clamped"

    def holding(self, tau: np.ndarray | None) -> None:
        """What the drive's safe state applies (None: it cannot say): after a re-arm the rate limit
        starts from there."""
        if tau is not None:
            self.held = np.clip(tau, -self.limits.torque, self.limits.torque)
        self.held_seq = -1

    def _watchdog_trips(self) -> bool:
        return (
            self.consecutive_misses >= self.limits.watchdog_misses
            or self.since_valid >= self.limits.watchdog_timeout - 1e-12
        )

    def rearm(self) -> None:
        self.safe = False
        self.counts["rearmed"] += 1
        self.consecutive_misses = 0
        self.since_valid = 0.0
