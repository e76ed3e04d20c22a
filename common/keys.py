"""Zenoh key expressions of a run, built in one place.

Data of run `<run>` lives under `ctm/<run>/<kind>`. Each service announces itself with a
liveliness token `ctm/alive/<service>/<run>/<schema hash>/<scenario hash>`: a peer built from
other message definitions, or given another scenario, shows up with another hash and is refused
before tick 0 with a message that says what differs, instead of failing later on a payload it
cannot decode or running another experiment under the same name.
"""

from __future__ import annotations

import re
from typing import NamedTuple

from common.messages import MESSAGES, SCHEMA_HASH

ROOT = "ctm"
ALIVE = "alive"
SERVICES = ("plant", "controller", "recorder")
_RUN_ID = re.compile(r"[A-Za-z0-9_.\-]+")


class KeyExprError(ValueError):
    """A run id or key that cannot be used."""


def check_run_id(run: str) -> str:
    """`run`, if it is one key chunk that cannot collide with the liveliness tree."""
    if not _RUN_ID.fullmatch(run) or run == ALIVE:
        raise KeyExprError(f"run id {run!r}: use letters, digits, '_', '.', '-' (and not {ALIVE!r})")
    return run


def data_key(run: str, kind: str) -> str:
    if kind not in MESSAGES:
        raise KeyExprError(f"unknown message kind {kind!r}: one of {', '.join(MESSAGES)}")
    return f"{ROOT}/{check_run_id(run)}/{kind}"


def data_keys(run: str) -> dict[str, str]:
    """kind → key, for every message kind of the run."""
    return {kind: data_key(run, kind) for kind in MESSAGES}


def rearm_key(run: str) -> str:
    """The plant's queryable that takes its gateway out of the safe state (`ctm arm`)."""
    return f"{ROOT}/{check_run_id(run)}/rearm"


def scenario_key(run: str, service: str) -> str:
    """Each service's queryable that answers with the run's resolved scenario as it holds it (JSON):
    for a peer whose token carries another scenario hash, and for a controller written outside ctm
    that must build itself from the run it joins (`ctm/<run>/scenario/plant`)."""
    return f"{ROOT}/{check_run_id(run)}/scenario/{service}"


def run_wildcard(run: str) -> str:
    """Everything a run publishes (what the recorder subscribes to)."""
    return f"{ROOT}/{check_run_id(run)}/**"


class Token(NamedTuple):
    service: str
    run: str
    schema_hash: str
    scenario_hash: str


def token_key(service: str, run: str, scenario_hash: str, schema_hash: str = SCHEMA_HASH) -> str:
    return f"{ROOT}/{ALIVE}/{service}/{check_run_id(run)}/{schema_hash}/{scenario_hash}"


def tokens_of_run(run: str) -> str:
    """The liveliness tokens of every service of the run, whatever its hashes."""
    return f"{ROOT}/{ALIVE}/*/{check_run_id(run)}/*/*"


def parse_token(key: str) -> Token:
    """Service, run, message-schema hash and scenario hash of a liveliness token key."""
    parts = key.split("/")
    if len(parts) != 6 or parts[:2] != [ROOT, ALIVE]:
        raise KeyExprError(f"{key!r} is not a ctm liveliness token "
                           f"({ROOT}/{ALIVE}/<service>/<run>/<schema hash>/<scenario hash>)")
    return Token(*parts[2:])
