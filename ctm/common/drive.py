"""The Drive interface: all that a hardware integrator writes to put an arm behind ctm.

The gateway runtime (`services/gateway`) owns everything else, once, for every drive: the tick
(the drive's clock where it has one, else the wall clock), the torque that is due, the Gateway
state machine with its limits, watchdog and re-arm, events, liveliness, progress, real-time
scheduling, lockstep for drives that can step, and the end of the run. It calls a drive's methods
from one thread, its tick loop, in this order: `enable()` once before tick 0; then every tick
`read()`, and either `write(tau)` or, while the gateway holds the drive in its safe state,
`hold()`; `enable()` again on a re-arm; `stop()` once after the last tick or whatever ended the run, before
the closing Event; `close()` once at the end, whatever happened.

A drive is a class constructed with the run's Scenario; its own settings come from the
scenario's `[plant.options]` table. Its capabilities are class attributes, so that `ctm drives`
can list them without opening any hardware; what depends on the arm (joint names, torque limits)
is set by the constructor. The simulators are drives too (`services/plant_sim`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, ClassVar, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from ctm.common.scenario import Scenario


class Reading(NamedTuple):
    """The joint positions at the current tick [rad], and velocities [rad/s] where measured.

    `applied`: where the drive measured that the torque over the last tick was not what it was
    given (a servo's own torque limit), the torque that did apply [N·m]; the State reports it,
    `clamped`, instead of the gateway's. None: what it was given applied."""

    q: np.ndarray
    dq: np.ndarray | None = None
    applied: np.ndarray | None = None


class GroundTruth(NamedTuple):
    """What only a simulator knows at the current tick: the true state and the external torque."""

    q: np.ndarray
    dq: np.ndarray
    tau_d: np.ndarray


class DriveFault(RuntimeError):
    """A drive method raised during a run: the runtime stops the run and names the drive and method."""


class Drive(ABC):
    """Base class of drives: every drive subclasses it (`from ctm.drive import Drive`).

    Required: `read`, `write`, `hold`, and the instance attributes `joints` and `torque_limit`.
    The rest has defaults here."""

    measures_velocity: ClassVar[bool] = False  # read() gives dq
    steps: ClassVar[bool] = False  # can run lockstep: write() advances it by one tick at once (a simulator)
    owns_clock: ClassVar[bool] = False  # read() returns at the drive's own next cycle (the runtime does not wait)
    has_truth: ClassVar[bool] = False  # ground_truth() gives the true state (a simulator)
    latency: ClassVar[int] = 0  # ticks between write() and the torque taking effect (1: at the next SYNC)
    description: ClassVar[str] = ""

    joints: list[str]  # joint names, in the controller's order
    torque_limit: np.ndarray  # |τ_j| the drive accepts [N·m]

    def __init__(self, scenario: Scenario) -> None:
        self.period = scenario.period

    @classmethod
    def check_options(cls, options: dict[str, object]) -> None:
        """Refuse, with a ScenarioError naming the option, what the scenario's `[plant.options]`
        holds that this drive cannot take. Called where the run starts, before any drive opens
        (so a typo is one line, not a plant that fails later); by default every table passes and
        the constructor checks its own settings."""

    def enable(self) -> None:
        """Make the drive ready to take torques: before tick 0, and when re-armed after the safe state."""

    @abstractmethod
    def read(self) -> Reading:
        """The positions (and velocities) of the current tick."""

    @abstractmethod
    def write(self, tau: np.ndarray) -> None:
        """Apply `tau` [N·m] over the coming tick (already checked and clamped by the gateway)."""

    @abstractmethod
    def hold(self) -> np.ndarray | None:
        """Be in the drive's own safe state (hold or brake) over the coming tick; called every tick
        while the gateway is safe. Returns the torque that applies, or None if the drive cannot say."""

    def ground_truth(self) -> GroundTruth:
        """Simulators only (`has_truth`): the true state of the current tick."""
        raise NotImplementedError(f"{type(self).__name__} has no ground truth (has_truth is False)")

    def stop(self) -> None:
        """The controlled stop at every end of the run, normal or not: bring the arm to rest in the
        drive's stop state, before the closing Event. What goes wrong there (a fault) raises, and
        the closing Event says so (the run is `aborted`)."""

    def notes(self) -> list[str]:
        """What the drive did that the run's log should say, once each (a limit capped, a fault
        reset); the runtime publishes them as `drive` Events after enable() and stop()."""
        return []

    def close(self) -> None:
        """Release the hardware; called once at the end of the run, after an error too."""


REQUIRED_METHODS = ("read", "write", "hold")
CAPABILITIES = {"velocity": "measures_velocity", "lockstep": "steps", "clock": "owns_clock", "truth": "has_truth",
                "latency": "latency"}


def missing_members(cls: type) -> list[str]:
    """What `cls` lacks of the drive interface (empty: nothing)."""
    missing = []
    for name in REQUIRED_METHODS:
        method = getattr(cls, name, None)
        if not callable(method) or method is getattr(Drive, name):
            missing.append(f"{name}()")
    return missing


def capabilities(cls: type) -> dict[str, object]:
    """The capabilities of a drive class as `ctm drives --json` lists them (defaults where absent)."""
    return {key: getattr(cls, attr, getattr(Drive, attr)) for key, attr in CAPABILITIES.items()}
