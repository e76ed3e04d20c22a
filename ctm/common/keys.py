"""Zenoh key expressions of a run, built in one place.

Data of run `<run>` lives under `ctm/<run>/<kind>`. Each service announces itself with a
liveliness token `ctm/alive/<service>/<run>/<schema hash>/<scenario hash>`: a peer built from
other message definitions, or given another scenario, shows up with another hash and is refused
before tick 0 with a message that says what differs, instead of failing later on a payload it
cannot decode or running another experiment under the same name.

The agent on each machine (ctm/agent.py) lives under `ctm/agent/<name>/…`, with the token
`ctm/alive/agent/<name>`; whoever asks agents to run a run holds `ctm/alive/launcher/<run>` while
it lasts. Both tokens have four chunks, so a run's token subscription (six) never sees them, and
`agent` is no run id, so `ctm/agent/…` is never a run's data.
"""

from __future__ import annotations

import re
from typing import NamedTuple

ROOT = "ctm"
ALIVE = "alive"
AGENT = "agent"
LAUNCHER = "launcher"
SERVICES = ("plant", "controller", "recorder")
_RUN_ID = re.compile(r"[A-Za-z0-9_.\-]+")


class KeyExprError(ValueError):
    """A run id or key that cannot be used."""


def check_run_id(run: str) -> str:
    """`run`, if it is one key chunk that cannot collide with the liveliness tree or the agents'."""
    if not _RUN_ID.fullmatch(run) or run in (ALIVE, AGENT):
        raise KeyExprError(f"run id {run!r}: use letters, digits, '_', '.', '-' (and not {ALIVE!r} or {AGENT!r})")
    return run


def check_agent_name(name: str) -> str:
    """`name`, if it is one key chunk."""
    if not _RUN_ID.fullmatch(name):
        raise KeyExprError(f"agent name {name!r}: use letters, digits, '_', '.', '-'")
    return name


def data_key(run: str, kind: str) -> str:
    from ctm.common.messages import MESSAGES  # here: `ctm arm` needs keys, not the messages' schemas

    if kind not in MESSAGES:
        raise KeyExprError(f"unknown message kind {kind!r}: one of {', '.join(MESSAGES)}")
    return f"{ROOT}/{check_run_id(run)}/{kind}"


def data_keys(run: str) -> dict[str, str]:
    """kind → key, for every message kind of the run."""
    from ctm.common.messages import MESSAGES

    return {kind: data_key(run, kind) for kind in MESSAGES}


def batch_key(run: str) -> str:
    """Where a lockstep sender puts its Batches (common/messages.py): what it has for the recorder
    over several ticks, each message sealed for its own data key."""
    from ctm.common.messages import BATCH

    return f"{ROOT}/{check_run_id(run)}/{BATCH}"


def batched_key(run: str, service: str) -> str:
    """Each lockstep service's queryable that says which message kinds it sends in Batches (JSON
    list), sealed as the handshake's reply is: what the recorder need not subscribe to."""
    return f"{ROOT}/{check_run_id(run)}/batched/{service}"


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


def token_key(service: str, run: str, scenario_hash: str, schema_hash: str | None = None) -> str:
    """The token of `service` (schema hash: default this ctm's)."""
    if schema_hash is None:
        from ctm.common.messages import SCHEMA_HASH

        schema_hash = SCHEMA_HASH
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


def agent_key(name: str, request: str) -> str:
    """An agent's queryable: `info`, `start` or `stop` (`*` for the name: every agent's)."""
    return f"{ROOT}/{AGENT}/{name if name == '*' else check_agent_name(name)}/{request}"


def agent_status_key(name: str, run: str) -> str:
    """An agent's queryable that tells how the services of `run` it started are doing."""
    return f"{agent_key(name, 'runs')}/{check_run_id(run)}"


def agent_log_key(name: str, run: str) -> str:
    """An agent's queryable that hands out, chunk by chunk, the log its recorder of `run` wrote."""
    return f"{agent_key(name, 'log')}/{check_run_id(run)}"


def agent_token(name: str) -> str:
    return f"{ROOT}/{ALIVE}/{AGENT}/{name if name == '*' else check_agent_name(name)}"


def launcher_token(run: str) -> str:
    """Held by whoever asked agents to run `run`: when it goes, the agents stop the run's services."""
    return f"{ROOT}/{ALIVE}/{LAUNCHER}/{run if run == '*' else check_run_id(run)}"
