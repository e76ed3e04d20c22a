"""`ctm run` without `--inproc`: plant, controller and recorder as three OS processes on this machine.

The plant listens on an endpoint of the run's own (in lockstep a Unix socket in its scratch
directory, in realtime a free loopback port; the others connect to it), so runs started side by
side neither share a link nor, with run ids in every key, see each other's messages. The launcher
shows a progress bar from the plant's `progress` lines once a run takes more than a second, stops
every service if one fails (quoting its stderr) or when it is stopped itself (Ctrl-C, SIGTERM: the
recorder then finalises the log), and evaluates the MCAP.

Supervising, stopping, the bar and the outcome see the services through `Where`, so that a run
placed on the agents of other machines (ctm.apps.placement) goes through the same code.
"""

from __future__ import annotations

import re
import secrets
import socket
import subprocess
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, Protocol

import msgspec
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ctm.common.keys import SERVICES, check_run_id
from ctm.common.result import CpuUse, RunResult
from ctm.common.scenario import Scenario, to_json
from ctm.common.setup import validate
from ctm.apps.forkserver import Service
from ctm.runtime.cores import ServiceCpus, lockstep_cores
from ctm.runtime.cputime import from_output
from ctm.runtime.log import LogError, read_log
from ctm.runtime.output import err_console, problems
from ctm.apps.evaluate import of_log
from ctm.runtime.runkey import write_key
from ctm.runtime.signals import on_stop_signals
from ctm.services.gateway.drives import check as check_drive

PEER_TIMEOUT_S = 30.0  # generous: three services import the stack at once on a small machine
POLL_S = 0.1
# A service that fails takes the others down within a second or so (they see it go), and a plant
# whose drive faults leaves only after the recorder: stopped at once, they would not say why.
FAILURE_GRACE_S = 2.0
# How long a service has to end after SIGTERM before SIGKILL: the recorder writes what it has
# received but not yet written (lockstep lets it fall behind by seconds) before it finalises the log.
STOP_GRACE_S = {"recorder": 30.0}
STOP_GRACE_DEFAULT_S = 5.0
SHOW_AFTER_S = 1.0
TAIL_LINES = 15


class LaunchError(RuntimeError):
    """A distributed run that failed; the text names the service and quotes its stderr."""


class OutputError(LaunchError):
    """An output directory that cannot take the log."""


def new_run_id(scenario: Scenario) -> str:
    """Scenario, method, time and a random suffix: unique, readable, and one key chunk."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", scenario.name)
    return f"{name}-{scenario.control.method}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


SOCKET_PATH_MAX = 100  # a Unix socket's address holds 108 bytes on Linux, fewer elsewhere


def local_endpoint(directory: Path, mode: str) -> str:
    """Where a plant listens for services of this machine only. Lockstep: a Unix socket in
    `directory`, which costs a message less CPU than TCP on loopback (a bare round trip 113 against
    136–146 µs, measured here) and has no port to race for; a free port where the path would not fit
    one. Realtime: a free loopback port. Its kernel buffers ride out a recorder the machine starves
    for a moment, a Unix socket's do not: realtime drops what its queues cannot take, and over one
    the log of a 1 kHz run beside three busy loops kept 346 of its 3000 States."""
    path = Path(directory).resolve() / "plant.sock"
    if mode == "lockstep" and len(str(path)) <= SOCKET_PATH_MAX:
        return f"unixsock-stream/{path}"
    return f"tcp/127.0.0.1:{free_port()}"


def serve_command(service: str, spec: Path, run_id: str, peer_timeout: float, key_file: Path, transport: list[str],
                  mcap: Path | None = None, live: int | None = None, rt_priority: int | None = None) -> list[str]:
    """The `ctm serve` arguments of one service; `transport` its Zenoh options (--connect, --config …).
    Each service says the CPU time it used as it exits (`cpu_of`)."""
    argv = [service, str(spec), "--run", run_id, "--peer-timeout", f"{peer_timeout:g}", "--key-file", str(key_file),
            "--cpu-report", *transport]
    if service == "recorder":
        return [*argv, "--out", str(mcap), *([] if live is None else ["--live", str(live)])]
    priority = [] if rt_priority is None else ["--rt-priority", str(rt_priority)]  # None: the services' default
    return [*argv, *(["--progress"] if service == "plant" else []), *priority]


def commands(spec: Path, run_id: str, mcap: Path, endpoint: str, peer_timeout: float, key_file: Path,
             live: int | None = None, rt_priority: int | None = None) -> dict[str, list[str]]:
    """The three services on loopback: the plant listens on `endpoint`, the others connect to it."""
    transport = {"plant": ["--listen", endpoint], "controller": ["--connect", endpoint],
                 "recorder": ["--connect", endpoint]}
    return {name: serve_command(name, spec, run_id, peer_timeout, key_file, transport[name], mcap, live, rt_priority)
            for name in SERVICES}


class Where(Protocol):
    """Where a run's services run, as supervising, stopping and reporting them see it: processes
    on this machine (`Services`) or on the agents of other machines (ctm.apps.placement.Placed)."""

    tick: int  # the plant's latest tick

    def failed(self) -> list[str]: ...

    def running(self) -> bool: ...

    def returncode(self, name: str) -> int | None: ...

    def tail(self, name: str) -> str: ...

    def stop(self) -> None: ...

    def sample_rss(self) -> None: ...  # what each service holds resident, into `rss_mb` (where it can tell)


class Services:
    """The running service processes (ctm.apps.forkserver), their output files, and the plant's latest
    tick (a `Where`; an agent keeps one per service it started)."""

    def __init__(self, args: dict[str, list[str]], scratch: Path, cpus: ServiceCpus | None = None) -> None:
        self.stderr = {name: scratch / f"{name}.stderr" for name in args}
        self.stdout = {name: scratch / f"{name}.stdout" for name in args}
        self.procs = {name: Service(arguments, self.stdout[name], self.stderr[name], (cpus or {}).get(name))
                      for name, arguments in args.items()}
        self.tick = 0
        self.ticked: list[tuple[float, int]] = []  # (monotonic s, tick) of each progress line as it came
        self.rss_mb: dict[str, float] = {}
        if "plant" in self.procs:
            threading.Thread(target=self._read_progress, daemon=True).start()

    def _read_progress(self) -> None:
        """Follow the plant's `progress <tick> <ticks>` lines as it writes them."""
        plant = self.procs["plant"]
        while not self.stdout["plant"].exists() and plant.poll() is None:
            time.sleep(POLL_S)
        with open(self.stdout["plant"]) as lines:
            partial = ""
            while True:
                partial += lines.readline()
                if not partial.endswith("\n"):  # nothing new, or a line still being written
                    if plant.poll() is not None:
                        return
                    time.sleep(POLL_S / 2)
                    continue
                word, _, rest = partial.partition(" ")
                partial = ""
                if word == "progress":
                    self.tick = int(rest.split()[0])
                    self.ticked.append((time.monotonic(), self.tick))

    @property
    def ticks_per_s(self) -> float | None:
        """The plant's ticks per second from its first progress line (tick 1) to its last: the run's
        pace without its start-up and ending (None: too short a run to tell)."""
        if len(self.ticked) < 2 or self.ticked[-1][0] <= self.ticked[0][0]:
            return None
        (started, first), (last_seen, last) = self.ticked[0], self.ticked[-1]
        return (last - first) / (last_seen - started)

    def sample_rss(self) -> None:
        """Each running service's peak resident memory so far [MB] (Linux's VmHWM), kept in `rss_mb`."""
        for name, proc in self.procs.items():
            try:
                with open(f"/proc/{proc.pid}/status") as status:
                    peak = next(line for line in status if line.startswith("VmHWM:"))
            except (OSError, StopIteration):  # gone, or not Linux
                continue
            self.rss_mb[name] = int(peak.split()[1]) / 1024

    def cpu_of(self) -> dict[str, CpuUse]:
        """The CPU time each service that has exited said it used (a killed one says nothing)."""
        said = {name: from_output(path.read_text(errors="replace")) for name, path in self.stdout.items()
                if path.exists()}
        return {name: use for name, use in said.items() if use is not None}

    def failed(self) -> list[str]:
        return [name for name, proc in self.procs.items() if proc.poll() not in (None, 0)]

    def running(self) -> bool:
        return any(proc.poll() is None for proc in self.procs.values())

    def returncode(self, name: str) -> int | None:
        return self.procs[name].poll()

    def tail(self, name: str) -> str:
        lines = self.stderr[name].read_text(errors="replace").strip().splitlines()[-TAIL_LINES:]
        return "\n".join(f"    {line}" for line in lines) or "    (no output)"

    def stop(self) -> None:
        """SIGTERM to whatever still runs (the recorder then finalises its log), SIGKILL if it lingers."""
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.terminate()
        signalled = time.monotonic()
        for name, proc in self.procs.items():
            try:
                proc.wait(timeout=max(0.0, signalled + STOP_GRACE_S.get(name, STOP_GRACE_DEFAULT_S) - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@contextmanager
def progress_bar(enabled: bool, run_id: str, steps: int) -> Iterator[Callable[[int], None]]:
    """A function of the latest tick that draws a bar, once the run has lasted SHOW_AFTER_S."""
    bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("ticks"),
                   TimeElapsedColumn(), console=err_console, transient=True)
    task = bar.add_task(run_id, total=steps)
    started = time.monotonic()

    def show(tick: int) -> None:
        if enabled and not bar.live.is_started and time.monotonic() - started > SHOW_AFTER_S:
            bar.start()
        bar.update(task, completed=tick)

    try:
        yield show
    finally:
        bar.stop()


def supervise(services: Where, show: Callable[[int], None], once_running: Callable[[], None] | None = None) -> list[str]:
    """Wait for every service to exit; at the first failure give the rest FAILURE_GRACE_S to end by
    themselves, then stop them. Returns the services that failed (none: all exited 0).
    `once_running` is called once the plant is past tick 0 (every service has started by then)."""
    while True:
        if once_running is not None and services.tick > 0:
            once_running()
            once_running = None
        if services.failed():
            deadline = time.monotonic() + FAILURE_GRACE_S
            while services.running() and time.monotonic() < deadline:
                time.sleep(POLL_S)
            failed = services.failed()
            services.stop()
            return failed
        if not services.running():
            return []
        show(services.tick)
        services.sample_rss()
        time.sleep(POLL_S)


def failure_report(services: Where, failed: list[str]) -> str:
    return "\n".join(f"  {name} {ended(services.returncode(name))}:\n{services.tail(name)}" for name in failed)


def ended(code: int | None) -> str:
    return "was lost" if code is None else f"exited with {code}"


@contextmanager
def signals_as_interrupt() -> Iterator[list[int]]:
    """SIGTERM handled as Ctrl-C is, in the main thread: the launcher then stops its services and
    finalises the run instead of dying alone. Yields the list that receives the signal's number."""
    caught: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return

    def interrupt(signum: int, _frame: object) -> None:
        caught.append(signum)
        raise KeyboardInterrupt

    with on_stop_signals(interrupt):
        yield caught


def check_output(out_dir: Path) -> None:
    """`out_dir` exists (made if need be) and takes a file, or an OutputError that says why not."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=out_dir).close()
    except OSError as err:
        raise OutputError(f"--out {out_dir}: cannot write a log there ({err.strerror or err})") from None


def run_distributed(scenario: Scenario, out_dir: Path, progress: bool = True, run_id: str | None = None,
                    peer_timeout: float = PEER_TIMEOUT_S, endpoint: str | None = None,
                    live: int | None = None, rt_priority: int | None = None, key_file: Path | None = None) -> RunResult:
    """Run `scenario` over Zenoh as three processes; its metrics and outcome, as `evaluate` gives
    them, plus `mcap` (and `failed`, the services that did not exit 0, and `signal`, if a signal
    stopped the run). A run that failed before its recorder wrote a log raises LaunchError.

    The plant listens on `endpoint` (default: `local_endpoint`, a Unix socket in the run's scratch
    directory in lockstep), where others may join the run; with `live`, the recorder serves the run to
    Foxglove on that WebSocket port as it goes; `rt_priority` sets the realtime plant's and
    controller's SCHED_FIFO priority (0: none). The services authenticate each other with the key
    in `key_file` (default: a new one, for this run only)."""
    validate(scenario)  # a bad scenario is one clear error here, not three services failing
    check_drive(scenario)
    check_output(Path(out_dir))
    run_id = check_run_id(run_id or new_run_id(scenario))
    mcap = Path(out_dir) / f"{run_id}.mcap"
    with tempfile.TemporaryDirectory(prefix="ctm-run-") as scratch:
        endpoint = endpoint or local_endpoint(Path(scratch), scenario.clock.mode)
        spec = Path(scratch) / "scenario.json"
        spec.write_bytes(to_json(scenario))
        own_key = key_file is None
        if own_key:
            key_file = Path(scratch) / "run.key"
            write_key(key_file, run_id)
        argv = commands(spec, run_id, mcap, endpoint, peer_timeout, key_file, live, rt_priority)
        # Once every service has read it, the run's own key leaves the disk: a launcher killed
        # with SIGKILL (which no handler sees) cannot leave it behind in its scratch directory.
        forget_key = (lambda: key_file.unlink(missing_ok=True)) if own_key else None
        with lockstep_cores(scenario.clock.mode) as cpus:
            services, failed, caught = supervised(lambda: Services(argv, Path(scratch), cpus), run_id, scenario.steps,
                                                  progress, forget_key)
        report = failure_report(services, failed) if services else ""
        codes = {name: services.returncode(name) for name in failed}
        cpu = services.cpu_of() if services else {}
    return msgspec.structs.replace(outcome(mcap, report, codes, caught), rss_mb=services.rss_mb if services else {},
                                   cpu=cpu, ticks_per_s=services.ticks_per_s if services else None)


def supervised(start: Callable[[], Where], run_id: str, steps: int,
               progress: bool, once_running: Callable[[], None] | None = None) -> tuple[Where | None, list[str], list[int]]:
    """Start the services, show the bar, wait for them (stopping the rest at the first failure), and
    stop them all when done or when SIGTERM or Ctrl-C comes. Returns them (None if stopped before
    they all started), those that failed, and the signal that stopped the run, if one did."""
    services, failed = None, []
    with signals_as_interrupt() as caught:
        try:
            services = start()
            with progress_bar(progress, run_id, steps) as show:
                failed = supervise(services, show, once_running)
        except KeyboardInterrupt:
            pass
        finally:
            if services is not None:
                services.stop()
    return services, failed, caught


def outcome(mcap: Path, report: str, failed: dict[str, int | None], caught: list[int]) -> RunResult:
    """The run's result from its log, with what failed and the signal that stopped it."""
    if not mcap.is_file():
        raise LaunchError(f"the distributed run failed before its recorder wrote a log:\n{report}")
    try:
        log = read_log(mcap)
    except LogError as err:
        raise LaunchError(f"the distributed run left no readable log ({err}):\n{report}") from None
    problems("warning", [log.warning] * bool(log.warning) + log.problems)
    return msgspec.structs.replace(of_log(log, mcap), failed=failed, failure=report if failed else None,
                                   signal=caught[0] if caught else None)
