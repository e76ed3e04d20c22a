"""`ctm run SCENARIO --on plant=A,controller=B,recorder=C`: a run whose services the agents of other
machines start (ctm/agent.py), supervised from here as a local run is.

The launcher holds the token `ctm/alive/launcher/<run>` while the run lasts (the agents stop its
services when it goes), finds the agents by their tokens and asks each what it is
(`ctm/agent/*/info`), places every service (common.agents.place), and asks each agent to start
its service with the resolved scenario, the run id and a new run key. From then on `Placed` is the
run's `Where` for ctm.apps.launch: the same supervision, progress bar, stop on a failure or a signal,
and outcome as a local run, fed by polling each agent's `ctm/agent/<name>/runs/<run>`. Once the
services have exited, the recorder's MCAP comes back into `--out` from its agent in chunks, checked
by size and SHA-256, and the agents forget the run.

Every request is sealed with the fleet key (common/fleet.py) and every reply taken only if the
agent sealed it to that request: a stranger can neither ask the agents nor answer for them nor
read their answers, and the run key goes to each agent sealed to it.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Sequence

import msgspec

import ctm
from ctm.common.agents import (AgentInfo, Fetch, LogChunk, PlacementError, RunStatus, ServiceStatus, Start, Started,
                           Stop, decode, encode, place)
from ctm.common.auth import new_key, seal
from ctm.common.fleet import decrypt, reply_associated, request_key, requester_name, seal_run_key
from ctm.common.keys import SERVICES, agent_key, agent_log_key, agent_status_key, agent_token, check_run_id, launcher_token
from ctm.common.messages import SCHEMA_HASH
from ctm.common.result import RunResult
from ctm.runtime.output import warning
from ctm.common.scenario import Scenario, to_json
from ctm.common.setup import validate
from ctm.runtime.zconfig import unseen_hint
from ctm.apps.launch import (PEER_TIMEOUT_S, LaunchError, check_output, failure_report, new_run_id, outcome,
                        supervised)

if TYPE_CHECKING:
    import zenoh

DISCOVERY_S = 5.0  # how long to look for the agents a placement names
SETTLE_S = 0.5  # a peer learns of agents beyond the one it connects to by gossip: until none is new for this long
START_S = 60.0  # an agent checks the scenario (loads the robot, the drive) before it answers
ANSWER_S = 10.0  # for any other request
STOP_S = 20.0  # for the services to exit once stopped: SIGTERM, then SIGKILL after 5 s
POLL_S = 0.2


class NoAnswer(LaunchError):
    """An agent that did not answer a request."""


class Fleet:
    """The operator's side of the fleet credential, on its session: requests sealed with this
    process's own sender name and a counter that grows with the clock, replies checked."""

    def __init__(self, session: zenoh.Session, fleet: bytes) -> None:
        self.session, self.fleet, self.key = session, fleet, request_key(fleet)
        self.sender, self.counter = requester_name(), 0
        self._lock = threading.Lock()  # the poller's requests and the main thread's

    def send(self, key: str, payload: bytes, timeout: float) -> tuple[int, object]:
        """Start the query; its counter and its replies (an iterator), for `replies`."""
        with self._lock:  # counters leave in the order they are given
            self.counter = max(time.time_ns(), self.counter + 1)
            return self.counter, self.session.get(key, payload=payload, timeout=timeout,
                                                  attachment=seal(self.key, key, self.sender, self.counter, payload))

    def replies(self, sent: tuple[int, object]) -> Iterator[tuple[bytes | None, str]]:
        """(payload, "") of each reply the agent sealed for this query, (None, its text) of each refusal
        (error replies cannot be sealed: anyone can make one), as they come; a reply that is not
        sealed for this query is left out."""
        counter, replies = sent
        for reply in replies:
            if reply.ok is None:
                yield None, reply.err.payload.to_bytes().decode(errors="replace")
                continue
            associated = reply_associated(str(reply.ok.key_expr), counter)
            payload = decrypt(self.fleet, reply.ok.payload.to_bytes(), associated)
            if payload is not None:
                yield payload, ""


def ask(fleet: Fleet, key: str, request: msgspec.Struct | None, reply: type[msgspec.Struct],
        timeout: float = ANSWER_S) -> msgspec.Struct:
    """The reply to one request; PlacementError with the agent's reason if it refused, NoAnswer if it
    said nothing. A sealed answer wins over any refusal: a stranger can make those."""
    refused = ""
    for payload, refusal in fleet.replies(fleet.send(key, b"" if request is None else encode(request), timeout)):
        if payload is not None:
            return decode(reply, payload)
        refused = refused or refusal
    if refused:
        raise PlacementError(refused)
    raise NoAnswer(f"no answer on {key} within {timeout:g} s (sealed with this fleet key)")


def agents_on(fleet: Fleet, names: Sequence[str] = (), timeout: float = DISCOVERY_S) -> list[AgentInfo]:
    """The agents on the network, each as it describes itself. Their tokens say who is there, asked
    until no new one has come for SETTLE_S and every one of `names` is there, or for `timeout`."""
    session = fleet.session
    deadline = time.monotonic() + timeout
    seen: set[str] = set()
    since = time.monotonic()
    while time.monotonic() < deadline and (time.monotonic() - since < SETTLE_S or not set(names) <= seen):
        found = {str(reply.ok.key_expr).rsplit("/", 1)[1]
                 for reply in session.liveliness().get(agent_token("*"), timeout=1.0) if reply.ok is not None}
        if found != seen:
            seen, since = found, time.monotonic()
        time.sleep(POLL_S / 2)
    infos: dict[str, AgentInfo] = {}
    deadline = time.monotonic() + ANSWER_S
    refusals: set[str] = set()
    while seen - infos.keys() and time.monotonic() < deadline:  # a queryable may trail its token a moment
        for payload, refusal in fleet.replies(fleet.send(agent_key("*", "info"), b"", 1.0)):
            try:
                info = decode(AgentInfo, payload) if payload is not None else None
            except ValueError:
                continue  # not an agent of this protocol: leave it out
            refusals.update({refusal} - {""})
            if info is not None and info.name in seen:
                infos[info.name] = info
    for name in sorted(seen - infos.keys()):
        why = f" (refusals: {'; '.join(sorted(refusals))})" if refusals else ""
        warning(f"agent {name} is on the network but did not say what it is within {ANSWER_S:g} s{why}: left out")
    return sorted(infos.values(), key=lambda info: info.name)


class Placed:
    """A run's services on agents, as ctm.apps.launch supervises them (its `Where`)."""

    def __init__(self, fleet: Fleet, run: str, scenario: Scenario, agents: dict[str, AgentInfo],
                 rt_priority: int | None = None, peer_timeout: float = PEER_TIMEOUT_S) -> None:
        self.fleet, self.session, self.run = fleet, fleet.session, run
        self.at = {service: agent.name for service, agent in agents.items()}
        key, resolved = new_key(), to_json(scenario)  # the run's key: this run's only, as a local run's
        self.requests = {service: Start(run=run, service=service, scenario=resolved, version=ctm.__version__,
                                        sealed_key=seal_run_key(fleet.fleet, key, self.at[service], run, service),
                                        schema=SCHEMA_HASH, peer_timeout=peer_timeout, rt_priority=rt_priority)
                         for service in agents}
        self.started: list[str] = []
        self.status: dict[str, ServiceStatus] = {}
        self.lost: dict[str, str] = {}  # service → why it is gone without an exit code
        self.gone: set[str] = set()  # agents whose token is not there
        self._polling = threading.Event()
        self._poller = threading.Thread(target=self._poll, daemon=True, name=f"polls {run}")
        self._watch = self.session.liveliness().declare_subscriber(agent_token("*"), self._on_agent_token)

    def _on_agent_token(self, sample: zenoh.Sample) -> None:  # a callback: no Zenoh calls
        import zenoh

        name = str(sample.key_expr).rsplit("/", 1)[1]
        (self.gone.add if sample.kind == zenoh.SampleKind.DELETE else self.gone.discard)(name)

    def start(self) -> Placed:
        """Ask each agent for its service, loop first (a refusal then leaves less to undo); stop
        what was started if one refuses or a signal comes."""
        try:
            for service in SERVICES:
                ask(self.fleet, agent_key(self.at[service], "start"), self.requests[service], Started, START_S)
                self.started.append(service)
        except BaseException:
            self.stop()
            raise
        self._polling.set()
        self._poller.start()
        return self

    def _poll(self) -> None:
        while self._polling.is_set():
            self.refresh()
            time.sleep(POLL_S)

    def refresh(self) -> None:
        """Ask every agent of the run how its services are doing (all at once). A service is lost
        when its agent's token has gone and the agent does not answer (a token alone may go and
        come back with a link that was down for a moment)."""
        agents = {self.at[service] for service in self.started}
        pending = {agent: self.fleet.send(agent_status_key(agent, self.run), b"", ANSWER_S) for agent in agents}
        answered = set()
        for agent, sent in pending.items():
            for payload, _ in self.fleet.replies(sent):
                try:
                    status = decode(RunStatus, payload) if payload is not None else None
                except ValueError:
                    continue
                if status is not None:
                    answered.add(agent)
                    self._update(agent, status)
        for service in self.started:
            if self.at[service] in self.gone - answered:
                self.lost.setdefault(service, f"agent {self.at[service]} went away")

    def _update(self, agent: str, status: RunStatus) -> None:
        for service in (service for service in self.started if self.at[service] == agent):
            if service in status.services:
                self.status[service] = status.services[service]
            else:
                self.lost.setdefault(service, f"agent {agent} no longer holds it")

    @property
    def tick(self) -> int:
        return self.status.get("plant", ServiceStatus()).tick

    def returncode(self, name: str) -> int | None:
        return None if name in self.lost else self.status.get(name, ServiceStatus()).code

    def failed(self) -> list[str]:
        return [name for name in self.started if name in self.lost or self.returncode(name) not in (None, 0)]

    def running(self) -> bool:
        return any(name not in self.lost and self.returncode(name) is None for name in self.started)

    def tail(self, name: str) -> str:
        where = f"    (on agent {self.at[name]})"
        if name in self.lost:
            return f"{where} {self.lost[name]}"
        return f"{where}\n{self.status[name].tail or '    (no output)'}" if name in self.status else where

    def sample_rss(self) -> None:
        """Each agent samples its services' memory as it tells how they are doing (`refresh`)."""

    @property
    def rss_mb(self) -> dict[str, float]:
        return {name: status.rss_mb for name, status in self.status.items() if status.rss_mb}

    def tell(self, request: Stop) -> None:
        """Send `request` to every agent of the run at once and wait for their answers. What they say
        does not matter: one gone or deaf has its services stop with this session's token, or with their peers."""
        agents = {self.at[service] for service in self.started} - self.gone
        for sent in [self.fleet.send(agent_key(agent, "stop"), encode(request), ANSWER_S) for agent in agents]:
            list(self.fleet.replies(sent))

    def stop(self) -> None:
        """Ask the agents to stop the run's services (the recorder finalises its log), and wait
        until each has exited or is lost."""
        self.tell(Stop(run=self.run))
        deadline = time.monotonic() + STOP_S
        while self.running() and time.monotonic() < deadline:
            self.refresh()
            time.sleep(POLL_S)

    def fetch(self, mcap: Path) -> None:
        """The recorder's MCAP into `mcap`, chunk by chunk, checked by size and SHA-256; LaunchError if it cannot be."""
        agent = self.at["recorder"]
        part = mcap.with_name(mcap.name + ".part")
        sha256, offset, size, expected = hashlib.sha256(), 0, 1, ""
        try:
            with open(part, "wb") as out:
                while offset < size:
                    chunk = ask(self.fleet, agent_log_key(agent, self.run), Fetch(offset=offset), LogChunk)
                    if chunk.offset != offset or (not chunk.data and chunk.size > offset):
                        raise LaunchError(f"asked for byte {offset}, got {len(chunk.data)} from byte {chunk.offset}")
                    out.write(chunk.data)
                    sha256.update(chunk.data)
                    offset, size, expected = offset + len(chunk.data), chunk.size, chunk.sha256
            if (offset, sha256.hexdigest()) != (size, expected):
                raise LaunchError(f"{offset} bytes, sha256 {sha256.hexdigest()[:12]}; the agent's had {size} bytes, "
                                  f"sha256 {expected[:12]}")
            part.replace(mcap)
        except (PlacementError, LaunchError) as err:
            raise LaunchError(f"the log of run {self.run} did not come back from agent {agent}: {err}") from None
        finally:
            part.unlink(missing_ok=True)

    def close(self, forget: bool) -> None:
        """Stop polling; with `forget`, have the agents delete the run's files (the log included,
        once it is here), else they keep them until they stop."""
        self._polling.clear()
        if self._poller.is_alive():
            self._poller.join()  # its queries must not outlive the session
        self.tell(Stop(run=self.run, forget=forget))
        self._watch.undeclare()


def run_placed(scenario: Scenario, wanted: dict[str, str], out_dir: Path, config: zenoh.Config, fleet_key: bytes,
               progress: bool = True, run_id: str | None = None, peer_timeout: float = PEER_TIMEOUT_S,
               rt_priority: int | None = None) -> RunResult:
    """Run `scenario` with its services on the agents `wanted` selects (service → name or
    label=value; the others where place puts them), over the Zenoh of `config`, asking them with `fleet_key`: what
    ctm.apps.launch.run_distributed returns, plus `placement` (service → agent). PlacementError before
    anything runs when an agent is not there or refuses; LaunchError when the run left no log here."""
    import zenoh

    validate(scenario)  # the experiment, here; the drive where it is, by the plant's agent
    check_output(Path(out_dir))
    run_id = check_run_id(run_id or new_run_id(scenario))
    mcap = Path(out_dir) / f"{run_id}.mcap"
    try:
        session = zenoh.open(config)
    except zenoh.ZError as err:
        raise LaunchError(f"cannot reach the agents' network: {err}") from None
    with session:
        token = session.liveliness().declare_token(launcher_token(run_id))
        fleet = Fleet(session, fleet_key)
        agents = agents_on(fleet, [selector for selector in wanted.values() if "=" not in selector])
        if not agents and (hint := unseen_hint(session, json.loads(config.get_json("mode")))):
            raise PlacementError(f"no agent is on the network: this command has {hint}")
        placed = Placed(fleet, run_id, scenario, place(wanted, agents, ctm.__version__, SCHEMA_HASH),
                        rt_priority, peer_timeout)
        kept = False  # a log that did not come back stays with its agent
        try:
            _, failed, caught = supervised(placed.start, run_id, scenario.steps, progress)
            report = failure_report(placed, failed)
            if "recorder" in placed.started and "recorder" not in placed.lost:
                try:
                    placed.fetch(mcap)
                except LaunchError as err:
                    report, kept = f"{report}\n  {err}".lstrip("\n"), True
            codes = {name: placed.returncode(name) for name in failed}
        finally:
            placed.close(forget=not kept)
            token.undeclare()
    return msgspec.structs.replace(outcome(mcap, report, codes, caught), placement=placed.at, rss_mb=placed.rss_mb)
