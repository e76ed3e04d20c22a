"""`ctm agent`: the one long-running process per machine that starts a run's services there when asked.

It declares itself (the token `ctm/alive/agent/<name>`, and `ctm/agent/<name>/info`: its labels,
ctm version, schema hash, cores and load) and answers the requests of common/agents.py. It starts
nothing but `ctm serve plant|controller|recorder`, as the local launcher does (ctm.apps.launch.Services,
one per service), with a scenario it has checked as `ctm run` checks one (a plant's drive too, here
where the drive is), the run id and the run key it was given. It refuses a realtime plant or
controller its cores cannot hold beside those it runs. It stops a run's services when asked, when
the requester's token `ctm/alive/launcher/<run>` goes (its `ctm run` died, or lost the network),
and when it is stopped itself (SIGTERM, Ctrl-C). It answers how each service is doing (the plant's
tick; the exit code and the last lines of stderr once it has exited), and hands out the recorder's
MCAP in chunks.

It obeys only its operators: every request must be sealed with the fleet key (common/fleet.py)
installed on this machine, and its time within the window; one that is not is refused, counted
and said (the first, then every REFUSED_EVERY-th), never acted on. A request taken already (a
replay) is not acted on again, only answered again; every answer is sealed to its requester, and
the run key comes sealed to this agent. It imports only the drives it knows: the registered
ones (`ctm drives`) and the `module:Class` drives its own `--allow-drive` names, never one a request
names otherwise.

Zenoh callbacks only queue the query (or the token change) for the agent's own loop, which does
every reply and every other Zenoh call; a malformed request is an error reply naming what is
wrong, never the agent's end.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import queue
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Callable, Iterator, Optional

import msgspec
import typer

import ctm
from ctm.common.agents import (AgentInfo, Fetch, LogChunk, RunStatus, ServiceStatus, Start, Started, Stop, Stopping,
                           decode, encode, is_loop, loop_refusal, parse_labels)
from ctm.common.auth import verify
from ctm.common.fleet import Answer, FleetKeyError, RequestGuard, encrypt, open_run_key, reply_associated, request_key
from ctm.common.keys import (KeyExprError, agent_key, agent_log_key, agent_status_key, agent_token, check_agent_name,
                         check_run_id, launcher_token)
from ctm.common.messages import SCHEMA_HASH
from ctm.apps.launch import Services, serve_command
from ctm.runtime.runkey import read_fleet_key, write_key

if TYPE_CHECKING:
    import zenoh

POLL_S = 0.2  # how often the loop looks at its services and the stop flag
CHUNK_BYTES = 1 << 20  # of the log, per reply
REQUESTER_WAIT_S = 2.0  # for the requester's token to be known, when a start arrives before it
REFUSED_EVERY = 100  # after the first, every this many refused requests are said


class Refused(Exception):
    """A request the agent does not carry out; the text, its error reply, says why."""


@dataclass(frozen=True)
class Transport:
    """How the services an agent starts reach the others: the agent's own Zenoh options, or, with
    `service_configs`, a config per service (`plant.json5` …: deploy/secure gives each its own certificate)."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config: Path | None = None  # the agent's own file (--config, else $ZENOH_CONFIG)
    service_configs: Path | None = None

    def args(self, service: str) -> list[str]:
        config = self.service_configs / f"{service}.json5" if self.service_configs else self.config
        if config is not None:  # a client config: the --connect endpoints replace its own
            return ["--config", str(config), *endpoints("--connect", self.connect)]
        # The embedded peer: join the mesh where the agent joined it, or at the agent itself.
        return endpoints("--connect", [*self.connect, *reachable(self.listen)])


def endpoints(option: str, found: list[str] | tuple[str, ...]) -> list[str]:
    return [arg for endpoint in found for arg in (option, endpoint)]


def reachable(listen: tuple[str, ...]) -> list[str]:
    """The agent's listening endpoints as a process on its machine connects to them (fixed ports only)."""
    found = []
    for endpoint in listen:
        protocol, _, address = endpoint.partition("/")
        host, _, port = address.rpartition(":")
        if port not in ("", "0"):
            found.append(f"{protocol}/{'127.0.0.1' if host in ('0.0.0.0', '[::]') else host}:{port}")
    return found


@dataclass
class Job:
    """One service this agent started: its process, as the local launcher holds it, and its run's clock."""

    process: Services
    service: str
    mode: str
    told: bool = False  # its exit was said in the agent's output

    def code(self) -> int | None:
        return self.process.returncode(self.service)

    def status(self) -> ServiceStatus:
        code = self.code()
        if code is None:
            self.process.sample_rss()
        return ServiceStatus(tick=self.process.tick, code=code,
                             tail="" if code is None else self.process.tail(self.service),
                             rss_mb=self.process.rss_mb.get(self.service, 0.0))


def say(line: str) -> None:
    print(f"agent: {line}", file=sys.stderr, flush=True)


class Agent:
    """The agent on its Zenoh session (see the module's docstring)."""

    def __init__(self, session: zenoh.Session, name: str, labels: dict[str, str], transport: Transport,
                 workdir: Path, fleet: bytes, allowed_drives: frozenset[str] = frozenset()) -> None:
        self.session, self.name, self.labels = session, name, labels
        self.transport, self.workdir = transport, workdir
        self.fleet, self.request_key, self.guard = fleet, request_key(fleet), RequestGuard()
        self.allowed_drives = allowed_drives
        self.refused = 0  # requests without the fleet credential, or out of the window
        self.replayed = 0  # requests taken already, answered again
        self.runs: dict[str, dict[str, Job]] = {}
        self.forgotten: set[str] = set()  # runs whose files go once their services have exited
        self.requesters: set[str] = set()  # runs whose requester's token is there
        self.digests: dict[str, tuple[int, str]] = {}
        self.inbox: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        handlers = {agent_key(name, "info"): self.info, agent_key(name, "start"): self.start,
                    agent_key(name, "stop"): self.stop, f"{agent_key(name, 'runs')}/*": self.status,
                    f"{agent_key(name, 'log')}/*": self.log}
        self._declared = [session.declare_queryable(key, self._queued(handler)) for key, handler in handlers.items()]
        self._declared.append(session.liveliness().declare_subscriber(launcher_token("*"), self._on_requester,
                                                                      history=True))
        self._declared.append(session.liveliness().declare_token(agent_token(name)))

    # Callbacks: no Zenoh calls here, only the queue.
    def _on_requester(self, sample: zenoh.Sample) -> None:
        import zenoh

        key, present = str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT
        self.inbox.put(lambda: self.on_requester(key, present))

    def _queued(self, handler: Callable[[zenoh.Query], list[tuple[str, msgspec.Struct]]]) -> Callable:
        return lambda query: self.inbox.put(lambda: self.answer(query, handler))

    def answer(self, query: zenoh.Query, handler: Callable[[zenoh.Query], list[tuple[str, msgspec.Struct]]]) -> None:
        """Reply to `query` with what `handler` makes of it, each reply sealed to the requester, or with
        an error that says why not; a request without the fleet credential is refused unread, and
        one taken already is answered again as it was, not carried out twice."""
        with query:
            asked = str(query.key_expr)
            attachment = None if query.attachment is None else query.attachment.to_bytes()
            origin = verify(self.request_key, asked, payload_of(query) or b"", attachment)
            why, again = ("it does not prove the fleet credential", None) if origin is None else self.guard.check(
                origin, time.time_ns())
            if why:
                self.refuse(asked, why)
                query.reply_err(f"agent {self.name} refused the request: {why}")
                return
            if again is None:
                answer = self.carry_out(query, handler)
                self.guard.remember(origin, answer)
            else:
                answer = again
                self.replayed += 1
                if self.replayed == 1 or self.replayed % REFUSED_EVERY == 0:
                    say(f"answered a request on {asked} taken already again, not carried out twice "
                        f"({self.replayed} so far)")
            for key, payload, refusal in answer:
                if payload is None:
                    query.reply_err(refusal)
                else:
                    query.reply(key, encrypt(self.fleet, payload, reply_associated(key, origin.counter)))

    def carry_out(self, query: zenoh.Query, handler: Callable[[zenoh.Query], list[tuple[str, msgspec.Struct]]]
                  ) -> Answer:
        try:
            return [(key, encode(reply), "") for key, reply in handler(query)]
        except (Refused, ValueError, OSError) as err:  # ValueError: malformed, a bad id, a bad scenario, a sealed key
            return [("", None, str(err))]
        except Exception as err:  # a request must never end the agent: say what broke instead
            return [("", None, f"agent {self.name} failed on this request: {type(err).__name__}: {err}")]

    def refuse(self, asked: str, why: str) -> None:
        self.refused += 1
        if self.refused == 1 or self.refused % REFUSED_EVERY == 0:
            say(f"refused a request on {asked}: {why} ({self.refused} refused so far)")

    def serve(self, stopped: threading.Event) -> None:
        while not stopped.is_set():
            try:
                self.inbox.get(timeout=POLL_S)()
            except queue.Empty:
                pass
            self.tidy()

    def jobs(self) -> list[tuple[str, Job]]:
        return [(run, job) for run, jobs in self.runs.items() for job in jobs.values()]

    def loops(self) -> list[str]:
        return [f"{run}/{job.service}" for run, job in self.jobs() if is_loop(job.service, job.mode) and job.code() is None]

    def info(self, query: zenoh.Query) -> list[tuple[str, msgspec.Struct]]:
        running = [f"{run}/{job.service}" for run, job in self.jobs() if job.code() is None]
        return [(agent_key(self.name, "info"), AgentInfo(
            name=self.name, labels=self.labels, version=ctm.__version__, schema=SCHEMA_HASH, host=socket.gethostname(),
            cores=len(os.sched_getaffinity(0)), load=os.getloadavg()[0], services=running, loops=len(self.loops())))]

    def start(self, query: zenoh.Query) -> list[tuple[str, msgspec.Struct]]:
        request = decode(Start, payload_of(query))
        mode = self.admit(request)
        folder = self.folder(request.run)
        folder.mkdir(parents=True, exist_ok=True)
        self.forgotten.discard(request.run)
        spec = folder / f"{request.service}.json"
        spec.write_bytes(request.scenario)
        key_file = folder / "run.key"
        write_key(key_file, request.run, open_run_key(self.fleet, request.sealed_key, self.name, request.run,
                                                      request.service))
        argv = serve_command(request.service, spec, request.run, request.peer_timeout, key_file,
                             self.transport.args(request.service), folder / f"{request.run}.mcap",
                             rt_priority=request.rt_priority)
        job = Job(Services({request.service: argv}, folder), request.service, mode)
        self.runs.setdefault(request.run, {})[request.service] = job
        pid = job.process.procs[request.service].pid
        say(f"started the {request.service} of run {request.run} (pid {pid})")
        return [(agent_key(self.name, "start"), Started(agent=self.name, run=request.run, service=request.service,
                                                         pid=pid))]

    def admit(self, request: Start) -> str:
        """The run's clock mode, if this agent may start the service; Refused naming why not."""
        from ctm.common.scenario import ScenarioError, from_json
        from ctm.common.setup import validate
        from ctm.services.gateway.drives import check as check_drive

        if (request.version, request.schema) != (ctm.__version__, SCHEMA_HASH):
            raise Refused(f"agent {self.name} runs ctm {ctm.__version__} (schema {SCHEMA_HASH}), the request comes "
                          f"from ctm {request.version} (schema {request.schema}): install the same ctm on both")
        check_run_id(request.run)
        held = self.runs.get(request.run, {}).get(request.service)
        if held is not None and held.code() is None:
            raise Refused(f"agent {self.name} already runs the {request.service} of run {request.run}")
        try:
            scenario = from_json(request.scenario)
            validate(scenario)
            if request.service == "plant":
                self.known_drive(scenario.plant.drive)
                check_drive(scenario)  # here, where the drive is
        except (msgspec.DecodeError, msgspec.ValidationError, ScenarioError) as err:
            raise Refused(f"agent {self.name} refuses the scenario of run {request.run}: {err}") from None
        cores = len(os.sched_getaffinity(0))
        if why := loop_refusal(self.name, request.service, request.run, scenario.clock.mode, self.loops(), cores):
            raise Refused(why)
        if not self.requester_there(request.run):
            raise Refused(f"no requester holds {launcher_token(request.run)}: agent {self.name} runs a service only "
                          "for a requester that is there to stop it")
        return scenario.clock.mode

    def known_drive(self, drive: str) -> None:
        """Refuse, before anything is imported, a `module:Class` drive this agent's --allow-drive does not name."""
        if ":" in drive and drive not in self.allowed_drives:
            raise Refused(f"agent {self.name} does not load drive {drive}: it runs the registered drives (`ctm "
                          "drives`) and the module:Class drives its own --allow-drive names")

    def folder(self, run: str) -> Path:
        """Where the run's files go: `run-<id>`, so that no run id ('..' is one) names another directory."""
        return self.workdir / f"run-{run}"

    def requester_there(self, run: str) -> bool:
        if run not in self.requesters:  # its token may be on its way still
            replies = self.session.liveliness().get(launcher_token(run), timeout=REQUESTER_WAIT_S)
            if any(reply.ok is not None for reply in replies):
                self.requesters.add(run)
        return run in self.requesters

    def stop(self, query: zenoh.Query) -> list[tuple[str, msgspec.Struct]]:
        request = decode(Stop, payload_of(query))
        running = self.stop_run(request.run, "as asked")
        if request.forget and request.run in self.runs:
            self.forgotten.add(request.run)
        return [(agent_key(self.name, "stop"), Stopping(agent=self.name, run=request.run, services=running))]

    def stop_run(self, run: str, why: str) -> list[str]:
        """SIGTERM to the run's running services, SIGKILL to those that linger, in threads of their
        own (waiting must not hold up the loop); the services that were running."""
        running = [job for job in self.runs.get(run, {}).values() if job.code() is None]
        for job in running:
            threading.Thread(target=job.process.stop, daemon=True, name=f"stops {run}/{job.service}").start()
        if running:
            say(f"stopping the {' and the '.join(job.service for job in running)} of run {run}, {why}")
        return [job.service for job in running]

    def on_requester(self, key: str, present: bool) -> None:
        run = key.rsplit("/", 1)[1]
        if present:
            self.requesters.add(run)
            return
        self.requesters.discard(run)
        self.stop_run(run, "its requester went away")

    def status(self, query: zenoh.Query) -> list[tuple[str, msgspec.Struct]]:
        import zenoh

        asked = zenoh.KeyExpr(str(query.key_expr))
        known = [run for run in self.runs if asked.intersects(zenoh.KeyExpr(agent_status_key(self.name, run)))]
        if not known and "*" not in str(asked):  # a run this agent does not hold (or no longer)
            return [(str(asked), RunStatus(agent=self.name, run=str(asked).rsplit("/", 1)[1], services={}))]
        return [(agent_status_key(self.name, run), RunStatus(
            agent=self.name, run=run, services={service: job.status() for service, job in self.runs[run].items()}))
            for run in known]

    def log(self, query: zenoh.Query) -> list[tuple[str, msgspec.Struct]]:
        run = str(query.key_expr).rsplit("/", 1)[1]
        request = decode(Fetch, payload_of(query))
        job = self.runs.get(run, {}).get("recorder")
        if job is None:
            raise Refused(f"agent {self.name} holds no recorder of run {run}")
        if job.code() is None:
            raise Refused(f"the recorder of run {run} on agent {self.name} is still running")
        mcap = self.folder(run) / f"{run}.mcap"
        if not mcap.is_file():
            raise Refused(f"the recorder of run {run} on agent {self.name} wrote no log (exit code {job.code()})")
        size, sha256 = self.digests.setdefault(run, digest(mcap))
        with open(mcap, "rb") as f:
            f.seek(request.offset)
            data = f.read(CHUNK_BYTES)
        return [(agent_log_key(self.name, run), LogChunk(size=size, sha256=sha256, offset=request.offset, data=data))]

    def tidy(self) -> None:
        """Say which services have exited, and delete the forgotten runs whose services all have."""
        for run, job in self.jobs():
            if not job.told and (code := job.code()) is not None:
                job.told = True
                say(f"the {job.service} of run {run} exited with {code}")
        for run in [run for run in self.forgotten if all(job.code() is not None for job in self.runs[run].values())]:
            shutil.rmtree(self.folder(run), ignore_errors=True)
            del self.runs[run]
            self.digests.pop(run, None)
            self.forgotten.discard(run)

    def shutdown(self) -> None:
        """Stop every service (all at once: each may take its 5 s), then leave."""
        stopping = [threading.Thread(target=job.process.stop) for _, job in self.jobs() if job.code() is None]
        for thread in stopping:
            thread.start()
        for thread in stopping:
            thread.join()
        if self.refused or self.replayed:
            say(f"refused {self.refused} requests without the fleet credential or out of its window; answered "
                f"{self.replayed} replayed ones again, carrying out none")
        for declared in self._declared:
            declared.undeclare()


def payload_of(query: zenoh.Query) -> bytes | None:
    return None if query.payload is None else query.payload.to_bytes()


def digest(path: Path) -> tuple[int, str]:
    sha256 = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(CHUNK_BYTES):
            sha256.update(block)
    return path.stat().st_size, sha256.hexdigest()


def already_there(session: zenoh.Session, name: str) -> bool:
    return any(reply.ok is not None for reply in session.liveliness().get(agent_token(name), timeout=1.0))


def serve_agent(name: str, labels: dict[str, str], config: zenoh.Config, transport: Transport,
                workdir: Path | None, fleet: bytes, allowed_drives: frozenset[str] = frozenset()) -> int:
    """Run the agent until SIGTERM or Ctrl-C; its exit code."""
    import zenoh

    for module in ("ctm.common.setup", "ctm.services.gateway.drives"):  # what a start needs: loaded now, not on the first
        importlib.import_module(module)

    stopped = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stopped.set())
    with zenoh.open(config) as session, workspace(workdir, name) as folder:
        if already_there(session, name):
            say(f"an agent named {name} is already on this network: give this one another --name")
            return 1
        agent = Agent(session, name, labels, transport, folder, fleet, allowed_drives)
        say(f"{name} is up (labels: {', '.join(f'{k}={v}' for k, v in labels.items()) or 'none'}; "
            f"runs' files in {folder})")
        try:
            agent.serve(stopped)
        finally:
            agent.shutdown()
    say(f"{name} stopped")
    return 0


@contextmanager
def workspace(workdir: Path | None, name: str) -> Iterator[Path]:
    """`workdir` (made if need be), or a temporary directory removed on the way out."""
    if workdir is not None:
        workdir.mkdir(parents=True, exist_ok=True)
        yield workdir
        return
    with tempfile.TemporaryDirectory(prefix=f"ctm-agent-{name}-") as scratch:
        yield Path(scratch)


def command(
    name: Annotated[Optional[str], typer.Option(help="the agent's name, what `--on SERVICE=NAME` names "
                                                     "(default: the host name)")] = None,
    label: Annotated[Optional[list[str]], typer.Option(
        "--label", help="KEY=VALUE, repeatable: what `--on SERVICE=KEY=VALUE` matches, e.g. drive=true")] = None,
    connect: Annotated[Optional[list[str]], typer.Option("--connect", help="Zenoh endpoint to connect to, repeatable")] = None,
    listen: Annotated[Optional[list[str]], typer.Option("--listen", help="Zenoh endpoint to listen on, repeatable")] = None,
    config: Annotated[Optional[Path], typer.Option("--config", help="Zenoh JSON5 config (default: $ZENOH_CONFIG, "
                                                                    "else a loopback peer)")] = None,
    workdir: Annotated[Optional[Path], typer.Option(
        "--dir", help="where the runs' files go (scenario, key, stderr, the recorder's log) until the requester has "
                      "the log (default: a temporary directory, removed when the agent stops)")] = None,
    service_configs: Annotated[Optional[Path], typer.Option(
        "--service-configs", help="a directory of plant.json5, controller.json5 and recorder.json5: the Zenoh config "
                                  "of each service it starts (default: the agent's own)")] = None,
    fleet_key: Annotated[Optional[Path], typer.Option(
        "--fleet-key", envvar="CTM_FLEET_KEY", help="the fleet credential its operators hold (`ctm fleet-key`): "
                                                    "every request must prove it")] = None,
    allow_drive: Annotated[Optional[list[str]], typer.Option(
        "--allow-drive", help="a module:Class drive this agent may load, repeatable (registered ones always)")] = None,
) -> None:
    """Start services of runs on this machine when `ctm run --on` asks: one agent per machine.

    It obeys only requests sealed with its fleet key. Runs until SIGTERM or Ctrl-C, which stop every
    service it started. Exits 0 then, 1 if an agent of the same name is already on the network, 2
    for bad options."""
    import zenoh

    from ctm.runtime.transport import zenoh_config

    try:
        name = check_agent_name(name or socket.gethostname())
        labels = parse_labels(label or [])
        source = config or (Path(os.environ["ZENOH_CONFIG"]) if os.environ.get("ZENOH_CONFIG") else None)
        zenoh_options = zenoh_config(connect or (), listen or (), source)
        if fleet_key is None:
            raise FleetKeyError("an agent obeys only the holders of its fleet key: give --fleet-key FILE (or set "
                                "CTM_FLEET_KEY); `ctm fleet-key --out FILE` makes one, installed on each agent's "
                                "machine and the operator's")
        fleet = read_fleet_key(fleet_key)
    except (KeyExprError, ValueError, zenoh.ZError) as err:
        print(f"error: {err}", file=sys.stderr)
        raise typer.Exit(2)
    transport = Transport(tuple(connect or ()), tuple(listen or ()), source and source.resolve(),
                          service_configs and service_configs.resolve())
    raise typer.Exit(serve_agent(name, labels, zenoh_options, transport, workdir, fleet, frozenset(allow_drive or ())))
