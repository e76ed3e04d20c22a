"""Service processes forked from a warm server that has imported the services' code once.

A service in a fresh interpreter spends most of a short run importing NumPy, Pinocchio, SciPy and
Zenoh, and a run starts three of them at once on a small machine. multiprocessing's forkserver
imports them once per launcher and forks each service from there in milliseconds, so a campaign's
runs and the three services of one `ctm run` pay for the imports once. The preloaded modules
start no thread (BLAS is kept to one: the services' matrices are 6 × 6), so forking them is safe.

A daemonic process (a Dask worker's thread runs a campaign's run there) may not have children
of its own: there, each service is a fresh `python -m ctm.services.serve` process instead.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

from ctm.runtime.cores import pin

# ctm.cli too: a forked child imports the launcher's main module again (multiprocessing's rule), the
# `ctm` command's is ctm.cli, and a script that starts runs needs the `if __name__ == "__main__":` guard.
# typer._adapters: Typer converts a command's arguments through Pydantic, which it imports at the first
# parse; each service parsing its `ctm serve` line paid ~90 ms of CPU for it, three a run (forkserver
# skips a preload module that no longer exists).
PRELOAD = ("ctm.cli", "ctm.services.serve", "ctm.services.gateway.service", "ctm.services.controller.service",
           "ctm.services.recorder.service", "ctm.services.plant_sim.drive", "ctm.common.plant", "typer._adapters")


def context() -> multiprocessing.context.BaseContext:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # read by NumPy's BLAS as the server imports it
    forkserver = multiprocessing.get_context("forkserver")
    forkserver.set_forkserver_preload(list(PRELOAD))
    return forkserver


def serve(args: list[str], stdout: Path, stderr: Path, cpus: set[int] | None = None) -> None:
    """`ctm serve ARGS` in this (forked) process, its output to the two files, on `cpus` (None: any)."""
    pin(cpus)
    for fd, path in ((1, stdout), (2, stderr)):
        os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600), fd)
    os.environ.pop("ZENOH_CONFIG", None)  # a local run is self-contained
    from ctm.services.serve import serve as app

    app(args=args, prog_name="ctm serve")


# multiprocessing reads a forkserver child's exit status off its sentinel once; a second thread reading
# at the same moment (the launcher's progress reader, its supervisor, `Process.start()`, which polls
# every child) meets the end of the pipe, which it takes for exit code 255: a run that ended well
# reported its plant as failed with "exited with 0".
EXIT_READ = threading.Lock()


class Service:
    """One service process, with the part of subprocess.Popen's interface the launcher and its
    tests use (pid, poll, wait, returncode, send_signal, terminate, kill)."""

    def __init__(self, args: list[str], stdout: Path, stderr: Path, cpus: set[int] | None = None) -> None:
        if multiprocessing.current_process().daemon:
            env = {k: v for k, v in os.environ.items() if k != "ZENOH_CONFIG"}
            with open(stdout, "wb") as out, open(stderr, "wb") as err:
                self._popen = subprocess.Popen([sys.executable, "-m", "ctm.services.serve", *args], env=env,
                                               stdin=subprocess.DEVNULL, stdout=out, stderr=err)
            self.pid = self._popen.pid
            pin(cpus, self.pid)  # long before it opens Zenoh: its threads inherit them
            return
        self._popen = None
        self._process = context().Process(target=serve, args=(args, stdout, stderr, cpus), name=f"ctm serve {args[0]}")
        with EXIT_READ:  # start() polls the other children
            self._process.start()
        self.pid = self._process.pid

    @property
    def returncode(self) -> int | None:
        return self.poll()

    def poll(self) -> int | None:
        if self._popen is not None:
            return self._popen.poll()
        with EXIT_READ:
            return self._process.exitcode

    def wait(self, timeout: float | None = None) -> int:
        if self._popen is not None:
            return self._popen.wait(timeout)
        multiprocessing.connection.wait([self._process.sentinel], timeout)
        code = self.poll()
        if code is None:
            raise subprocess.TimeoutExpired(f"ctm serve {self.pid}", timeout)
        return code

    def send_signal(self, signum: int) -> None:
        if self.returncode is None:
            os.kill(self.pid, signum)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)
