"""Where a campaign's runs go: one run attempted in a worker (in process, or over Zenoh), and the
pools that hold the workers: this machine's processes (`Local`), or a Dask cluster (ctm.apps.cluster)
behind the same `Workers` and `Pool` protocols."""

from __future__ import annotations

import os
import time
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Callable, Iterator, Protocol

from ctm.common.result import RunResult
from ctm.common.scenario import Scenario
from ctm.runtime.log import LogWriter
from ctm.apps.evaluate import evaluate_log


@dataclass(frozen=True)
class Run:
    run_id: str
    values: dict[str, object]  # grid path → value, and "seed" when the campaign has seeds
    overrides: tuple[str, ...]  # `ctm run --set` assignments that make this run from the base
    scenario: Scenario


def mcap_path(out_dir: Path, run_id: str) -> Path:
    return out_dir / f"{run_id}.mcap"


def record_inproc(scenario: Scenario, path: Path, run_id: str) -> Path:
    """Plant and controller in this process (`run_inproc`), every message into an MCAP."""
    from ctm.common.drive import capabilities
    from ctm.common.messages import TICK_KINDS, Event
    from ctm.common.setup import validate
    from ctm.apps.inproc import run_inproc  # the numerical core, loaded by the runs, not by `ctm` itself
    from ctm.runtime.views import Views
    from ctm.services.gateway.drives import drive_class

    validate(scenario)  # before the writer: a rejected scenario leaves no file
    writer = LogWriter(path, scenario, run_id, views=Views(scenario))
    # As the recorder logs a run: log time is tick 0's wall-clock time plus the simulated time.
    tick0 = time.time_ns()
    truth = capabilities(drive_class(scenario.plant.drive))["truth"]
    start = Event(t=0.0, source="plant", kind="start", detail=f"{scenario.steps} ticks, in process", seq=0,
                  wall_ns=tick0, channels=[kind for kind in TICK_KINDS if truth or kind != "truth"])
    writer.write("event", start, tick0)
    run_inproc(scenario, lambda kind, message, t: writer.write(kind, message, tick0 + round(t * 1e9)))
    writer.close()
    return path


def execute_inproc(scenario: Scenario, out_dir: Path, run_id: str) -> RunResult:
    result, _ = evaluate_log(record_inproc(scenario, mcap_path(out_dir, run_id), run_id))
    return result


def execute_zenoh(scenario: Scenario, out_dir: Path, run_id: str) -> RunResult:
    from ctm.apps.launch import run_distributed

    return run_distributed(scenario, out_dir, progress=False, run_id=run_id)


Execute = Callable[[Scenario, Path, str], RunResult]
BACKENDS: dict[str, Execute] = {"zenoh": execute_zenoh, "inproc": execute_inproc}


# One lockstep run over Zenoh keeps ~1.3 cores busy (plant, controller, recorder; measured with
# paper-2link). On 2 cores, 6 runs of 5 s took 41 s one at a time, 33 s two at a time, 35 s three;
# later, loaded by other work, `benchmarks/campaign.py --concurrency 1,2,3,4` gave 8.7, 14.4, 13.4
# and 14.2 runs per minute: two at a time is at the peak within the noise.
CORES_PER_DISTRIBUTED_RUN = 1.3


def default_workers(backend: str) -> int:
    """Runs at a time that the machine sustains: one per core in process, fewer over Zenoh."""
    cores = os.cpu_count() or 1
    return max(1, cores if backend == "inproc" else round(cores / CORES_PER_DISTRIBUTED_RUN))


class Throughput:
    """Runs at a time over Zenoh, chosen by measured throughput: lockstep runs are deterministic, so
    how many share the machine changes only how soon they are done. Starting at `start`, each level
    is measured over as many finished runs as it runs at once (simulated seconds done per second);
    the next level up is tried while each does `GAIN` better than the one below, up to `most`; then
    the campaign settles on the best level measured."""

    GAIN = 1.05

    def __init__(self, start: int, most: int, clock: Callable[[], float] = time.monotonic) -> None:
        self.level, self.most, self.clock = max(1, start), max(1, most, start), clock
        self.rates: dict[int, float] = {}  # level → simulated seconds done per second
        self.settled = self.level >= self.most
        self._since, self._done, self._runs = clock(), 0.0, 0

    def finished(self, simulated_s: float) -> None:
        """A run of `simulated_s` seconds finished."""
        if self.settled:
            return
        self._done, self._runs = self._done + simulated_s, self._runs + 1
        if self._runs < self.level:
            return
        now = self.clock()
        self.rates[self.level] = self._done / max(now - self._since, 1e-9)
        below = self.rates.get(self.level - 1)
        if below is not None and self.rates[self.level] < self.GAIN * below or self.level >= self.most:
            self.level, self.settled = max(self.rates, key=self.rates.__getitem__), True
        else:
            self.level += 1
        self._since, self._done, self._runs = now, 0.0, 0


Attempted = tuple[RunResult | None, str, float]  # what `attempt` gives: the result, the error, seconds



def attempt(backend: str, scenario: Scenario, out_dir: Path, run_id: str) -> Attempted:
    """One run in a worker process: its metrics, or the error that stopped it (never raises)."""
    start = time.monotonic()
    try:
        return BACKENDS[backend](scenario, out_dir, run_id), "", time.monotonic() - start
    except Exception as err:  # a failed run is recorded, the campaign goes on
        return None, one_line(err), time.monotonic() - start


def one_line(err: BaseException) -> str:
    """An error as one CSV- and table-friendly line (stability reports span several)."""
    return " ".join(f"{type(err).__name__}: {err}".split())


class Pool(Protocol):
    """Where the runs of one `execute_all` go: this machine's processes or a Dask cluster."""

    def slots(self) -> int:
        """How many runs to keep submitted: as many as can run at once now."""

    def submit(self, run: Run) -> Future:
        """Start `run`; the future's value is what `collect` takes."""

    def collect(self, run: Run, value: object) -> Attempted:
        """The run's outcome on this machine, its MCAP in the out directory."""

    def shutdown(self) -> None:
        """Wait for the runs that are running; start no other."""


class Workers(Protocol):
    """A kind of pool, named in reports (`str`)."""

    def open(self, out_dir: Path) -> AbstractContextManager[Pool]: ...


@dataclass(frozen=True)
class Local:
    """Runs in spawned processes of this machine, `workers` at a time; None: one per core in
    process, and over Zenoh as many as measured throughput says (`Throughput`, from
    `default_workers` up to two per core)."""

    backend: str
    workers: int | None = None

    def __str__(self) -> str:
        if self.workers is None and self.backend == "zenoh":
            return f"{self.backend}, {default_workers(self.backend)} or more at a time, by measured throughput"
        return f"{self.backend}, {self.workers or default_workers(self.backend)} at a time"

    def throughput(self) -> Throughput:
        if self.workers is not None or self.backend != "zenoh":
            fixed = self.workers or default_workers(self.backend)
            return Throughput(fixed, fixed)
        return Throughput(default_workers(self.backend), 2 * (os.cpu_count() or 1))

    @contextmanager
    def open(self, out_dir: Path) -> Iterator[Pool]:
        chosen = self.throughput()
        with ProcessPoolExecutor(chosen.most, mp_context=get_context("spawn")) as executor:
            yield LocalPool(self, executor, out_dir, chosen)


@dataclass(frozen=True)
class LocalPool:
    where: Local
    executor: ProcessPoolExecutor
    out_dir: Path
    chosen: Throughput = field(default_factory=lambda: Throughput(1, 1))

    def slots(self) -> int:
        return self.chosen.level

    def submit(self, run: Run) -> Future:
        return self.executor.submit(attempt, self.where.backend, run.scenario, self.out_dir, run.run_id)

    def collect(self, run: Run, value: object) -> Attempted:
        self.chosen.finished(run.scenario.duration)
        return value  # the worker process wrote the MCAP where it belongs

    def shutdown(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
