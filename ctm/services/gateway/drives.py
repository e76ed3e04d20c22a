"""Which drive a run uses: the `ctm.drives` entry points, or any `module:Class`.

Built-in drives (the two simulators, the CiA 402 drive) and third-party ones are registered in
their package's metadata under the entry-point group `ctm.drives`:

    [project.entry-points."ctm.drives"]
    mydrive = "mypackage.drive:MyDrive"

A scenario's `plant.drive` (or `--drive`) names one of them, or gives `module:Class` directly
(the module importable from where the plant runs). Whatever cannot work is refused before tick 0,
in one line naming the drive and what it lacks.
"""

from __future__ import annotations

import importlib
import os
import sys
import threading
from collections.abc import Callable
from importlib.metadata import EntryPoint, entry_points
from typing import TypeVar

from ctm.common.drive import Drive, capabilities, missing_members
from ctm.common.scenario import Scenario, ScenarioError

GROUP = "ctm.drives"
IMPORT_TIMEOUT_S = 20.0  # a drive module's import (hardware libraries load in well under this)
T = TypeVar("T")


class DriveError(ScenarioError):
    """A drive that cannot be used for this run, with the reason."""


def registered() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def drive_class(name: str) -> type:
    """The class a drive name stands for, checked against the interface."""
    found = registered()
    if name in found:
        target = found[name].value
    elif ":" in name:
        target = name
    else:
        raise DriveError(f"plant.drive: unknown drive {name!r}: registered drives are {', '.join(sorted(found))}, "
                         "or give module:Class")
    module_name, _, class_name = target.partition(":")
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())  # after site-packages: a folder here named like a package never hides it
    module = guarded(f"plant.drive: cannot load drive {name!r} ({target})", lambda: importlib.import_module(module_name),
                     IMPORT_TIMEOUT_S)
    cls = getattr(module, class_name, None)
    if not isinstance(cls, type):
        raise DriveError(f"plant.drive: cannot load drive {name!r} ({target}): module {module_name} has no class "
                         f"{class_name}")
    if not issubclass(cls, Drive):
        raise DriveError(f"plant.drive: {target} is not a Drive: subclass ctm.drive.Drive (docs/drives.md)")
    if missing := missing_members(cls):
        raise DriveError(f"plant.drive: {target} does not implement the drive interface: missing {', '.join(missing)}")
    return cls


def guarded(what: str, call: Callable[[], T], timeout: float | None = None) -> T:
    """`call()`, with whatever a user's code does instead of returning made one DriveError that
    starts with `what`: any exception (SystemExit and KeyboardInterrupt included) or, with
    `timeout`, not returning in time (the call then runs on in a daemon thread that is abandoned)."""
    if timeout is None:
        return _caught(what, call)
    done: list[T] = []
    failed: list[DriveError] = []

    def attempt() -> None:
        try:
            done.append(_caught(what, call))
        except DriveError as err:
            failed.append(err)

    worker = threading.Thread(target=attempt, name="drive-import", daemon=True)
    worker.start()
    worker.join(timeout)
    if worker.is_alive():
        raise DriveError(f"{what}: it did not return within {timeout:g} s")
    if failed:
        raise failed[0]
    return done[0]


def _caught(what: str, call: Callable[[], T]) -> T:
    try:
        return call()
    except ScenarioError:  # the drive's own word on the scenario: already one line naming the field
        raise
    except BaseException as err:  # a user's module may raise anything, exit, or be interrupted while it loads
        raise DriveError(f"{what}: {type(err).__name__}: {err}") from None


def unfit(cls: type, scenario: Scenario, name: str) -> list[str]:
    """Why a drive class cannot run `scenario`, from its capabilities alone (empty: it can)."""
    can = capabilities(cls)
    found = []
    if scenario.control.method == "CV" and not can["velocity"]:
        found.append(f"method CV needs measured velocities and drive {name} measures none: use OB, PM, CDL or FD")
    if scenario.clock.mode == "lockstep" and not can["lockstep"]:
        found.append(f"drive {name} cannot step in lockstep: run it with clock.mode = \"realtime\"")
    return found


def check(scenario: Scenario) -> type:
    """The drive class of `scenario`, or a DriveError saying why it cannot run it."""
    name = scenario.plant.drive
    cls = drive_class(name)
    if problems := unfit(cls, scenario, name):
        raise DriveError("; ".join(problems))
    guarded(f"plant.options: drive {name!r} failed checking them", lambda: cls.check_options(scenario.plant.options))
    return cls


def open_drive(scenario: Scenario, dof: int) -> Drive:
    """The scenario's drive, constructed, for a robot of `dof` joints."""
    name = scenario.plant.drive
    drive = guarded(f"plant.drive: drive {name!r} failed in its constructor", lambda: check(scenario)(scenario))
    joints, limits = len(getattr(drive, "joints", ())), len(getattr(drive, "torque_limit", ()))
    if joints != dof or limits != dof:
        raise DriveError(f"drive {name} has {joints} joints and {limits} torque limits; the scenario's robot "
                         f"{scenario.robot} has {dof} joints")
    return drive


def listing() -> list[dict[str, object]]:
    """Every registered drive with what it can do, for `ctm drives`."""
    rows = []
    for name, ep in sorted(registered().items()):
        try:
            cls = drive_class(name)
        except DriveError as err:
            rows.append({"name": name, "target": ep.value, "error": str(err)})
            continue
        doc = (getattr(cls, "description", "") or cls.__doc__ or "").strip().splitlines()
        rows.append({"name": name, "target": ep.value, **capabilities(cls), "description": doc[0] if doc else ""})
    return rows
