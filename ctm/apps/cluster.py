"""Campaign runs on a Dask distributed cluster: `ctm campaign FILE --scheduler tcp://HOST:8786`.

Each run is one Dask task (`run_on_worker`) on one worker: `attempt`, as in a local campaign, over
Zenoh between the three services on that worker's machine, or `--inproc`, in a spawned process of
the worker's (`RunProcesses`). A run over Zenoh takes one unit of the worker resource `zenoh`, so
that a machine runs no more of them at once than it declared (`dask worker … --resources zenoh=N`,
N what `default_workers` gives there).

Where the workers see the client's out directory at the same path (a shared file system: the
client leaves a marker file there and each worker looks for it), they write each MCAP into it and
move it into place when it is complete; elsewhere the MCAP comes back with the task's result. The
client checks either by size and SHA-256 before the run counts.

A worker killed mid-run loses its tasks to the scheduler, which gives them to another worker
(Dask's `distributed.scheduler.allowed-failures`, 3 by default: a run that has killed four
workers fails with KilledWorker). Before anything runs, every worker must report the client's
ctm version and message-schema hash; a worker that joins later checks them in each task.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import socket
import tempfile
from collections import Counter
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import current_process, get_context
from pathlib import Path
from typing import Iterator

import msgspec
import dask
from distributed import Client, Worker
from distributed.comm import resolve_address
from distributed.diagnostics.plugin import WorkerPlugin
from rich.console import Console

from ctm.common.scenario import Scenario
from ctm.apps.pool import Attempted, Run, attempt, mcap_path, one_line

RESOURCE = "zenoh"  # worker resource: Zenoh runs the worker's machine holds at once
EXECUTOR = "ctm-runs"  # the worker executor that the runs go to (`RunProcesses`)


class ClusterError(RuntimeError):
    """A cluster that cannot take the runs (unreachable, of another version, no worker offers
    `zenoh`): one line for the command line."""


class VersionMismatch(RuntimeError):
    """A worker whose ctm or message schemas differ from the client's."""


class DeliveryError(RuntimeError):
    """An MCAP that did not arrive in the out directory as the worker wrote it."""


def identity() -> dict[str, str]:
    """This process's ctm version and message-schema hash (read at call time: what it runs)."""
    import ctm
    from ctm.common import messages

    return {"ctm": ctm.__version__, "schema": messages.SCHEMA_HASH}


def describe(ident: dict[str, str]) -> str:
    return f"ctm {ident['ctm']} (schema {ident['schema']})"


def mismatch(worker: str, found: dict[str, str], expected: dict[str, str]) -> str:
    return (f"version mismatch: worker {worker} runs {describe(found)}, this client {describe(expected)}; "
            "install the same ctm on both")


@dataclass(frozen=True)
class Share:
    """A marker file the client wrote into its out directory: a worker that reads the same token
    at the same path shares that directory."""

    marker: str
    token: str

    def visible(self) -> bool:
        try:
            return Path(self.marker).read_text() == self.token
        except OSError:
            return False


@dataclass(frozen=True)
class Sent:
    """A run's MCAP as its worker had it: the bytes, or None where the worker wrote it into the
    shared out directory itself."""

    size: int
    sha256: str
    data: bytes | None


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class RunProcesses(WorkerPlugin):
    """A pool of spawned processes on each worker, one per thread, that the runs execute in, as a
    local campaign's do: an --inproc run, and every run's MCAP writing and evaluation, is Python
    that in the worker's own threads would take turns for its one interpreter lock (16 --inproc
    runs on 2 cores: 34 runs/min in two threads, 70 in two processes).

    A daemonic worker process (a nanny's, unless `distributed.worker.daemon` is False) may not
    start processes: there the runs take the worker's threads."""

    idempotent = True  # registered by every campaign; the workers keep the first one's processes

    def setup(self, worker: Worker) -> None:
        if current_process().daemon:
            worker.executors[EXECUTOR] = worker.executors["default"]
        else:
            worker.executors[EXECUTOR] = ProcessPoolExecutor(worker.state.nthreads, mp_context=get_context("spawn"))


def in_threads(dask_worker: Worker) -> bool:
    return not isinstance(dask_worker.executors.get(EXECUTOR), ProcessPoolExecutor)


def run_on_worker(backend: str, scenario: Scenario, run_id: str, out_dir: str, share: Share,
                  expected: dict[str, str]) -> tuple[Attempted, Sent | None]:
    """One run on a Dask worker: `attempt`'s outcome and the MCAP, if the run left one."""
    if (found := identity()) != expected:  # what this process imported, on the worker's machine
        raise VersionMismatch(mismatch(f"on {socket.gethostname()}", found, expected))
    shared = share.visible()
    # In the shared directory itself, so that the finished log is moved into place atomically:
    # a resumed campaign never takes a log that a killed worker left half-written for complete.
    with tempfile.TemporaryDirectory(prefix=".ctm-attempt-", dir=out_dir if shared else None) as scratch:
        outcome = attempt(backend, scenario, Path(scratch), run_id)
        path = mcap_path(Path(scratch), run_id)
        if not path.is_file():
            return outcome, None
        data = path.read_bytes()
        if shared:
            os.replace(path, mcap_path(Path(out_dir), run_id))
    return outcome, Sent(len(data), digest(data), None if shared else data)


def place(sent: Sent, path: Path) -> None:
    """Write an MCAP that came back to `path`, or find the one a worker wrote there; either way
    check it against what the worker had."""
    if sent.data is not None:
        part = path.with_name(path.name + ".part")
        part.write_bytes(sent.data)
        os.replace(part, path)
    data = path.read_bytes()
    if (len(data), digest(data)) != (sent.size, sent.sha256):
        raise DeliveryError(f"{path}: {len(data)} bytes, sha256 {digest(data)[:12]}; the worker's had "
                            f"{sent.size} bytes, sha256 {sent.sha256[:12]}")


def capacity(client: Client, backend: str) -> int:
    """Runs the cluster's workers hold at once: their `zenoh` units, or their threads for --inproc."""
    workers = client.scheduler_info()["workers"].values()
    if backend == "zenoh":
        return int(sum(w["resources"].get(RESOURCE, 0) for w in workers))
    return sum(w["nthreads"] for w in workers)


def connect(address: str) -> Client:
    try:
        # An address that is no address fails here, before a Client exists: one that fails to
        # start on it leaves a loop that its finaliser waits for and then prints a traceback.
        resolve_address(address)
        return Client(address, set_as_default=False)
    except (OSError, ValueError) as err:  # unknown host or scheme, or unreachable (a timeout is an OSError)
        raise ClusterError(f"cannot reach the Dask scheduler at {address}: {err}") from None


def check_workers(client: Client, expected: dict[str, str]) -> None:
    for worker, found in client.run(identity, on_error="return").items():
        if isinstance(found, Exception):  # an older ctm without this module, say
            raise ClusterError(f"worker {worker} cannot run this ctm's tasks ({one_line(found)}); "
                               f"this client runs {describe(expected)}")
        if found != expected:
            raise ClusterError(mismatch(worker, found, expected))


@dataclass(frozen=True)
class Cluster:
    """The Dask cluster behind `address`; `workers` caps the runs at a time (default: its capacity)."""

    address: str
    backend: str
    workers: int | None = None

    def __str__(self) -> str:
        return f"{self.backend}, on the Dask cluster at {self.address}"

    @contextmanager
    def open(self, out_dir: Path) -> Iterator[ClusterPool]:
        client = connect(self.address)
        try:
            expected = identity()
            check_workers(client, expected)
            if capacity(client, self.backend) == 0:
                needs = (f" that offers the resource {RESOURCE!r} runs over Zenoh take (start workers with "
                         f'--resources "{RESOURCE}=N", see the README, or run --inproc)' if self.backend == "zenoh"
                         else "")
                raise ClusterError(f"the Dask scheduler at {self.address} has no worker{needs}")
            client.register_plugin(RunProcesses(), name=EXECUTOR)
            with marked(out_dir) as share:
                resources = {RESOURCE: 1} if self.backend == "zenoh" else None
                pool = ClusterPool(self, client, client.get_executor(pure=False, resources=resources),
                                   out_dir, share, expected)
                pool.announce()
                yield pool
                pool.summarise()
        finally:
            client.close()


@contextmanager
def marked(out_dir: Path) -> Iterator[Share]:
    out_dir.mkdir(parents=True, exist_ok=True)
    token = secrets.token_hex(8)
    marker = out_dir.resolve() / f".ctm-share-{token}"
    marker.write_text(token)
    try:
        yield Share(str(marker), token)
    finally:
        marker.unlink(missing_ok=True)


@dataclass
class ClusterPool:
    where: Cluster
    client: Client
    executor: Executor
    out_dir: Path
    share: Share
    expected: dict[str, str]
    delivered: Counter = field(default_factory=Counter)  # "written" by workers, "sent" back
    console: Console = field(default_factory=lambda: Console(stderr=True))

    def slots(self) -> int:
        # Asked again as runs finish, so that workers that join are used; at least one, so that a
        # campaign whose workers all died waits for the next instead of ending.
        return self.where.workers or max(1, capacity(self.client, self.where.backend))

    def submit(self, run: Run) -> Future:
        with dask.annotate(executor=EXECUTOR):
            return self.executor.submit(run_on_worker, self.where.backend, run.scenario, run.run_id,
                                        str(self.out_dir.resolve()), self.share, self.expected)

    def collect(self, run: Run, value: tuple[Attempted, Sent | None]) -> Attempted:
        (result, error, seconds), sent = value
        path = mcap_path(self.out_dir, run.run_id)
        if sent is not None:
            place(sent, path)
            self.delivered["sent" if sent.data is not None else "written"] += 1
        # The path where this machine has the log, as a local campaign's results say.
        return (msgspec.structs.replace(result, mcap=str(path)) if result else None), error, seconds

    def shutdown(self) -> None:
        self.executor.shutdown(wait=True)

    def announce(self) -> None:
        sees = self.client.run(self.share.visible)
        shared = sorted(w for w, yes in sees.items() if yes)
        apart = sorted(w for w, yes in sees.items() if not yes)
        lines = [f"Dask scheduler {self.where.address} (dashboard {self.client.dashboard_link}): "
                 f"{len(sees)} workers, {self.slots()} runs at a time"]
        if shared:
            lines.append(f"  write the MCAPs into {self.out_dir} directly (a path they share): {', '.join(shared)}")
        if apart:
            lines.append(f"  send the MCAPs back, checked by size and SHA-256: {', '.join(apart)}")
        if threads := sorted(w for w, yes in self.client.run(in_threads).items() if yes):
            lines.append("  run in threads, not processes (daemonic workers; start them with "
                         f"DASK_DISTRIBUTED__WORKER__DAEMON=False): {', '.join(threads)}")
        self.console.print("\n".join(lines), highlight=False, soft_wrap=True)

    def summarise(self) -> None:
        self.console.print(f"MCAPs in {self.out_dir}: {self.delivered['written']} written by the workers "
                           f"(shared path), {self.delivered['sent']} sent back and checked",
                           highlight=False, soft_wrap=True)
