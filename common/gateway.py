"""The gateway contract, as a pure state machine: what a plant does with the torques it is sent.

A simulator and a drive gateway share it: check every Torque (length, finite values, sequence),
clamp to per-joint torque limits and a torque-rate limit, hold the last torque on a deadline
miss, and trip a watchdog into a safe state after too many consecutive misses or too long without
a valid torque. It stays safe until re-armed. It never raises on bad input; it counts it.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from common.messages import Torque


@dataclass(frozen=True)
class Limits:
    torque: np.ndarray  # |τ_j| ≤ torque[j] [N·m]
    rate: float  # |Δτ_j| ≤ rate · T [N·m/s]; 0 disables
    watchdog_misses: int
    watchdog_timeout: float  # [s]

    def clamp(self, tau: np.ndarray, held: np.ndarray, period: float) -> np.ndarray:
        """`tau` within the torque limits and within rate · period of the torque `held` until now."""
        clamped = np.clip(tau, -self.torque, self.torque)
        if self.rate > 0.0:
            step = self.rate * period
            clamped = np.clip(clamped, held - step, held + step)
        return clamped


@dataclass
class Decision:
    """What to apply over the coming tick, and what to report about it."""

    tau: np.ndarray
    safe: bool
    events: list[tuple[str, str]] = field(default_factory=list)  # (kind, detail)


class Gateway:
    def __init__(self, limits: Limits, period: float, initial_tau: np.ndarray) -> None:
        self.limits = limits
        self.period = period
        self.held = np.array(initial_tau, dtype=float)
        self.counts: Counter[str] = Counter()
        self.consecutive_misses = 0
        self.since_valid = 0.0
        self.safe = False

    def _clamp(self, tau: np.ndarray) -> np.ndarray:
        clamped = self.limits.clamp(tau, self.held, self.period)
        if not np.array_equal(clamped, tau):
            self.counts["clamped"] += 1
        return clamped

    def check(self, torque: Torque, expected_seq: int) -> str | None:
        """Why `torque` must be rejected, or None if it is acceptable."""
        if torque.seq != expected_seq:
            return f"seq {torque.seq} where {expected_seq} was due"
        if len(torque.tau) != self.held.size:
            return f"{len(torque.tau)} torques for {self.held.size} joints"
        if not np.all(np.isfinite(torque.tau)):
            return "non-finite torque"
        return None

    def reject(self, reason: str) -> tuple[str, str]:
        self.counts["rejected"] += 1
        return ("rejected", reason)

    def decide(self, torque: Torque | None, expected_seq: int, safe_tau: np.ndarray) -> Decision:
        """The torque for the coming tick, given the command that is due (None: nothing arrived).

        `safe_tau` is what the safe state applies now (a simulator: gravity compensation plus
        damping; hardware: the drive's hold or brake)."""
        events: list[tuple[str, str]] = []
        reason = None if torque is None else self.check(torque, expected_seq)
        if torque is not None and reason is not None:
            events.append(self.reject(reason))
        valid = torque is not None and reason is None
        if valid:
            self.consecutive_misses = 0
            self.since_valid = 0.0
            if not self.safe:
                self.held = self._clamp(np.asarray(torque.tau, dtype=float))
        else:
            self.consecutive_misses += 1
            self.since_valid += self.period
            self.counts["missed"] += 1
        if not self.safe and self._watchdog_trips():
            self.safe = True
            self.counts["watchdog"] += 1
            events.append(("watchdog", f"{self.consecutive_misses} consecutive misses, "
                                       f"{self.since_valid * 1e3:.0f} ms without a valid torque: safe state"))
        if self.safe:
            self.held = np.clip(safe_tau, -self.limits.torque, self.limits.torque)
        return Decision(self.held.copy(), self.safe, events)

    def _watchdog_trips(self) -> bool:
        return (
            self.consecutive_misses >= self.limits.watchdog_misses
            or self.since_valid >= self.limits.watchdog_timeout - 1e-12
        )

    def rearm(self) -> None:
        self.safe = False
        self.consecutive_misses = 0
        self.since_valid = 0.0
