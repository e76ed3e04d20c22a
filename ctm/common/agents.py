"""The agent protocol: what `ctm run --on` asks the agent on each machine, what it answers, and the
decisions both sides make (where each service goes, whether a machine takes one more realtime loop).

Every request is a Zenoh query on a key of common/keys.py, its payload and its reply one of the
Structs here (MessagePack, as the run's own messages); a refusal is an error reply whose text says
why. An agent starts nothing but `ctm serve plant|controller|recorder` with a resolved scenario it
has checked, the run id and the run key it was given.

| key | request → reply |
| --- | --- |
| `ctm/agent/<name>/info` | — → `AgentInfo` |
| `ctm/agent/<name>/start` | `Start` → `Started` |
| `ctm/agent/<name>/stop` | `Stop` → `Stopping` |
| `ctm/agent/<name>/runs/<run>` | — → `RunStatus` |
| `ctm/agent/<name>/log/<run>` | `Fetch` → `LogChunk` |
"""

from __future__ import annotations

from typing import Annotated, Literal, Sequence

import msgspec
from msgspec import Meta

from ctm.common.fleet import SEALED_KEY_BYTES
from ctm.common.keys import SERVICES
from ctm.common.messages import Codec
from ctm.common.scenario import ScenarioError, load_table

Service = Literal["plant", "controller", "recorder"]
LOOP_SERVICES = ("plant", "controller")  # the two ends of the control loop


class PlacementError(ValueError):
    """A placement that cannot be: an agent that is not there, of another version, or that refused."""


class Request(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    """Base of the requests: an unknown field is an error, not silently ignored."""


class AgentInfo(msgspec.Struct, frozen=True, kw_only=True):
    """Who an agent is and what it runs now: its labels (`drive=true`), its ctm version and message
    schema hash, its machine's cores (those it may use) and 1-minute load average, the services it
    runs (`<run>/<service>`) and how many of them are realtime loops."""

    name: str
    labels: dict[str, str]
    version: str
    schema: str
    host: str
    cores: int
    load: float
    services: list[str]
    loops: int


class Start(Request):
    """Start one service of a run: the resolved scenario (JSON, as `ctm/<run>/scenario` gives it),
    the run's key sealed to the agent (common/fleet.py), and the requester's ctm version and schema
    hash (an agent of another refuses)."""

    run: str
    service: Service
    scenario: bytes
    sealed_key: Annotated[bytes, Meta(min_length=SEALED_KEY_BYTES, max_length=SEALED_KEY_BYTES)]
    version: str
    schema: str
    peer_timeout: Annotated[float, Meta(gt=0.0, le=3600.0)] = 30.0
    rt_priority: Annotated[int, Meta(ge=0, le=99)] | None = None  # None: the service's default


class Started(msgspec.Struct, frozen=True, kw_only=True):
    agent: str
    run: str
    service: str
    pid: int


class Stop(Request):
    """Stop the run's services on this agent (SIGTERM: the recorder finalises its log); `forget`:
    and delete what the agent kept of the run (its log included) once they have exited."""

    run: str
    forget: bool = False


class Stopping(msgspec.Struct, frozen=True, kw_only=True):
    agent: str
    run: str
    services: list[str]  # those that were still running


class ServiceStatus(msgspec.Struct, frozen=True, kw_only=True):
    """One service as its agent sees it: the plant's latest tick, the exit code once it has exited,
    and then the last lines of its stderr."""

    tick: int = 0
    code: int | None = None
    tail: str = ""
    rss_mb: float = 0.0  # its peak resident memory so far [MB] (0: the agent cannot tell)


class RunStatus(msgspec.Struct, frozen=True, kw_only=True):
    agent: str
    run: str
    services: dict[str, ServiceStatus]  # empty: the agent holds nothing of the run


class Fetch(Request):
    offset: Annotated[int, Meta(ge=0)] = 0


class LogChunk(msgspec.Struct, frozen=True, kw_only=True):
    """`data` from byte `offset` of the recorder's MCAP, whose whole `size` and SHA-256 every chunk repeats."""

    size: int
    sha256: str
    offset: int
    data: bytes


CODECS: dict[str, Codec] = {kind.__name__: Codec(kind) for kind in (
    AgentInfo, Start, Started, Stop, Stopping, RunStatus, Fetch, LogChunk)}


def decode(kind: type[msgspec.Struct], payload: bytes | None) -> msgspec.Struct:
    """The request in `payload`, or a ValueError that says what is wrong with it."""
    if payload is None:
        raise ValueError(f"a {kind.__name__} request needs a payload")
    try:
        return CODECS[kind.__name__].decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as err:
        raise ValueError(f"malformed {kind.__name__} request: {err}") from None


def encode(message: msgspec.Struct) -> bytes:
    return CODECS[type(message).__name__].encode(message)


def parse_labels(texts: Sequence[str]) -> dict[str, str]:
    """`k=v` labels, or a ValueError naming the one that is not."""
    labels = {}
    for text in texts:
        key, sep, value = text.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--label {text!r}: expected KEY=VALUE, e.g. drive=true")
        labels[key.strip()] = value.strip()
    return labels


def parse_on(texts: Sequence[str]) -> dict[str, str]:
    """`--on plant=NAME,controller=label=value …` as service → selector (an agent's name, or `label=value`)."""
    wanted = {}
    for item in (part for text in texts for part in text.split(",") if part.strip()):
        service, sep, selector = item.partition("=")
        if service.strip() not in SERVICES or not sep or not selector.strip():
            raise PlacementError(f"--on {item!r}: expected SERVICE=AGENT or SERVICE=LABEL=VALUE, the service one "
                                 f"of {', '.join(SERVICES)}")
        wanted[service.strip()] = selector.strip()
    return wanted


class Deploy(Request):
    """A scenario file's `[deploy]` table: where each service goes, as `--on` says it. Not part of the
    scenario (common/scenario.py drops it): the same experiment placed anywhere is the same experiment."""

    plant: str | None = None
    controller: str | None = None
    recorder: str | None = None


def deployment(source: str, overrides: Sequence[str] = ()) -> dict[str, str]:
    """The `[deploy]` table of a scenario (`--set deploy.plant=…` too) as service → selector."""
    _, table = load_table(source, overrides)
    try:
        deploy = msgspec.convert(table.get("deploy", {}), Deploy)
    except msgspec.ValidationError as err:
        raise ScenarioError(f"{source}: {err}".replace("`$", "`$.deploy")) from None
    return {service: selector for service in SERVICES if (selector := getattr(deploy, service)) is not None}


def matches(selector: str, agent: AgentInfo) -> bool:
    label, sep, value = selector.partition("=")
    return agent.labels.get(label) == value if sep else agent.name == selector


def describe(agents: Sequence[AgentInfo]) -> str:
    """The agents on the network, in one line: `a (drive=true), b, c`."""
    if not agents:
        return "no agent is on the network (is `ctm agent` running there, and do --connect/--config reach it?)"
    shown = [agent.name + (f" ({', '.join(f'{k}={v}' for k, v in agent.labels.items())})" if agent.labels else "")
             for agent in sorted(agents, key=lambda agent: agent.name)]
    return "the agents on the network are " + ", ".join(shown)


def place(wanted: dict[str, str], agents: Sequence[AgentInfo], version: str, schema: str) -> dict[str, AgentInfo]:
    """An agent for every service: the one `wanted` names, or among those it matches (and, for a
    service it leaves out, among all) the one with the fewest of this run's services so far, then
    the lightest load per core, then the first name: a run spreads over the machines it is given."""
    placed: dict[str, AgentInfo] = {}
    for service in SERVICES:
        selector = wanted.get(service)
        found = [agent for agent in agents if selector is None or matches(selector, agent)]
        if not found:
            what = f"labelled {selector}" if "=" in selector else f"named {selector}"
            raise PlacementError(f"{service}={selector}: no agent {what}; {describe(agents)}")
        fit = [agent for agent in found if (agent.version, agent.schema) == (version, schema)]
        if not fit:
            other = found[0]
            raise PlacementError(f"agent {other.name} runs ctm {other.version} (schema {other.schema}), this ctm "
                                 f"{version} (schema {schema}): install the same ctm on both")
        taken = [agent.name for agent in placed.values()]
        placed[service] = min(fit, key=lambda agent: (taken.count(agent.name), agent.load / agent.cores, agent.name))
    return placed


def is_loop(service: str, mode: str) -> bool:
    """A realtime run's plant and controller tick at 1 kHz on the wall clock: each takes a core."""
    return service in LOOP_SERVICES and mode == "realtime"


def loop_refusal(agent: str, service: str, run: str, mode: str, loops: Sequence[str], cores: int) -> str:
    """Why `agent`, running the realtime `loops` (`<run>/<service>`) on `cores` cores, cannot take
    one more ("" if it can). Each loop needs a core of its own: its tick spins the last 0.2 ms of
    every period under SCHED_FIFO, and a loop that shares a core with another misses deadlines
    whenever both are due. So a machine with two cores holds a run's plant and controller, as
    `ctm run` does locally, and one with a single core holds one of them."""
    if not is_loop(service, mode) or len(loops) < cores:
        return ""
    return (f"agent {agent} cannot take the {service} of realtime run {run}: it runs {len(loops)} realtime "
            f"loop{'s' * (len(loops) != 1)} ({', '.join(loops)}) on {cores} core{'s' * (cores != 1)}, and each "
            "realtime plant or controller needs a core of its own; place it on another agent")
