"""Drives for the tests of the runtime: each wrong, or special, in one way (loaded as module:Class)."""

from __future__ import annotations

import time

import numpy as np

from ctm.common.drive import Drive, Reading


class StillArm(Drive):
    """Two joints that never move: enough for the runtime's own behaviour."""

    def __init__(self, scenario) -> None:
        super().__init__(scenario)
        self.joints, self.torque_limit = ["a", "b"], np.array([5.0, 5.0])
        self.writes = 0

    def read(self) -> Reading:
        return Reading(np.zeros(len(self.joints)))

    def write(self, tau: np.ndarray) -> None:
        self.writes += 1

    def hold(self) -> None:
        return None


class ThreeJoints(StillArm):
    def __init__(self, scenario) -> None:
        super().__init__(scenario)
        self.joints, self.torque_limit = ["a", "b", "c"], np.ones(3)


class Faulty(StillArm):
    """Its fieldbus fails at the 200th write."""

    def write(self, tau: np.ndarray) -> None:
        super().write(tau)
        if self.writes == 200:
            raise ConnectionError("bus off")


class Clocked(StillArm):
    """Owns the clock, as a robot that calls its controller back would: read() returns at its own cycles."""

    owns_clock = True

    def __init__(self, scenario) -> None:
        super().__init__(scenario)
        self.next = None

    def read(self) -> Reading:
        now = time.perf_counter()
        self.next = now + self.period if self.next is None else self.next + self.period
        time.sleep(max(0.0, self.next - now))
        return super().read()


class NoHold(Drive):
    """A drive without its safe state."""

    joints, torque_limit = ["a", "b"], np.ones(2)

    def read(self) -> Reading:
        return Reading(np.zeros(2))

    def write(self, tau: np.ndarray) -> None:
        pass
