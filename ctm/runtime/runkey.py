"""The run's secret key on disk: what the launcher gives its services, what `ctm key` makes.

A key file is the key in hex and the run id it is for, on one line, readable by its owner only.
Every service of a run (plant, controller, recorder) needs the same one: it authenticates what
they send each other (common/auth.py). A service of another run refuses the file by name.
"""

from __future__ import annotations

import os
from pathlib import Path

from ctm.common.auth import RunKeyError, key_text, new_key, parse_key
from ctm.common.fleet import FleetKeyError, fleet_key_text, new_fleet_key, parse_fleet_key


def _write_secret(path: Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def write_key(path: Path, run: str, key: bytes | None = None) -> bytes:
    """`key` (default: a new one) for run `run`, written to `path` (mode 0600); returns it."""
    key = new_key() if key is None else key
    _write_secret(path, key_text(key, run))
    return key


def write_fleet_key(path: Path) -> bytes:
    """A new fleet key, written to `path` (mode 0600); returns it."""
    key = new_fleet_key()
    _write_secret(path, fleet_key_text(key))
    return key


def fleet_key_of(path: Path | None) -> bytes:
    """The fleet key a command was given, or a FleetKeyError that says how to give one."""
    if path is None:
        raise FleetKeyError("the agents obey only the holders of their fleet key: give --fleet-key FILE (or set "
                            "CTM_FLEET_KEY), the file installed on the agents' machines (`ctm fleet-key`)")
    return read_fleet_key(path)


def read_fleet_key(path: Path) -> bytes:
    """The fleet key in `path`, or a FleetKeyError naming the file and what is wrong."""
    try:
        return parse_fleet_key(Path(path).read_text(), str(path))
    except OSError as err:
        raise FleetKeyError(f"--fleet-key {path}: {err.strerror or err}") from None


def read_key(path: Path, run: str) -> bytes:
    """The key of run `run` in `path`, or a RunKeyError naming the file and what is wrong."""
    try:
        return parse_key(Path(path).read_text(), str(path), run)
    except OSError as err:
        raise RunKeyError(f"--key-file {path}: {err.strerror or err}") from None
