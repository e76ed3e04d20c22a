"""`ctm campaign --scheduler`: a real Dask scheduler and workers (`python -m dask scheduler|worker`,
processes started here), each run over Zenoh between the services on its worker.

On loopback the workers share the client's file system and write the MCAPs into `--out`; in the
network-namespace hosts their view of `--out` is an empty tmpfs (a mount namespace of their own),
as on another machine, so every MCAP comes back through Dask.
"""

from __future__ import annotations

import json
import re
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Iterator, Sequence

import psutil
import pytest
from distributed import Client
from typer.testing import CliRunner

from ctm.common.scenario import load_scenario
from ctm.cli import app
from ctm.apps.hosts import star
from ctm.apps.cluster import Share, VersionMismatch, identity, run_on_worker
from ctm.apps.launch import free_port
from test_campaign import complete, read_csv, write

FOUR = """
base = "paper-2link"
seeds = 2
[set]
duration = 2.0
[grid]
"control.method" = ["PM", "OB"]
"""
TIMING = ("seconds",)  # the run's wall time where it ran: the only column that may differ
DASK = [sys.executable, "-m", "dask"]
# Run a command with `--out` ($0) hidden behind an empty tmpfs, as a machine that does not share it.
HIDING = ["unshare", "--mount", "sh", "-c", 'mount -t tmpfs tmpfs "$0" && exec "$@"']
ROOT = os.geteuid() == 0 and shutil.which("ip") is not None and shutil.which("unshare") is not None
needs_root = pytest.mark.skipif(not ROOT, reason="network and mount namespaces need root, iproute2 and unshare")


def start(argv: Sequence[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """A process in a session of its own, so that killing its group takes all it started."""
    with open(log, "wb") as out:
        return subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                env={**os.environ, **(env or {})})


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def scheduler(tmp_path: Path, host: str = "127.0.0.1", port: int = 0, prefix: Sequence[str] = ()) -> subprocess.Popen:
    return start([*prefix, *DASK, "scheduler", "--host", host, "--port", str(port), "--dashboard-address", ":0",
                  "--scheduler-file", str(tmp_path / "scheduler.json")], tmp_path / "scheduler.log")


def scheduler_address(tmp_path: Path) -> str:
    deadline = time.monotonic() + 60
    while not (tmp_path / "scheduler.json").exists():
        assert time.monotonic() < deadline, (tmp_path / "scheduler.log").read_text()
        time.sleep(0.1)
    time.sleep(0.2)  # written in one go, but not atomically
    return json.loads((tmp_path / "scheduler.json").read_text())["address"]


def worker(address: str, log: Path, prefix: Sequence[str] = (), *extra: str,
           daemonic: bool = False) -> subprocess.Popen:
    """One worker process holding one run over Zenoh at a time, as the README starts it (not
    daemonic, so that its runs go to processes of their own; `daemonic`: as Dask starts it)."""
    return start([*prefix, *DASK, "worker", address, "--nworkers", "1", "--nthreads", "1",
                  "--resources", "zenoh=1", "--dashboard-address", ":0", *extra], log,
                 {} if daemonic else {"DASK_DISTRIBUTED__WORKER__DAEMON": "False"})


def wait_for_workers(address: str, count: int, prefix: Sequence[str] = ()) -> None:
    """Until `count` workers have joined (asked from `prefix`'s host, where the scheduler is)."""
    code = ("import sys; from distributed import Client; c = Client(sys.argv[1], timeout=60); "
            "c.wait_for_workers(int(sys.argv[2]), timeout=120); c.close()")
    subprocess.run([*prefix, sys.executable, "-c", code, address, str(count)], check=True, timeout=180)


@contextmanager
def loopback_cluster(tmp_path: Path, workers: int = 2, *extra: str) -> Iterator[tuple[str, list[subprocess.Popen]]]:
    with ExitStack() as stack:
        stack.callback(stop, scheduler(tmp_path))
        address = scheduler_address(tmp_path)
        procs = [worker(address, tmp_path / f"worker{i}.log", (), *extra) for i in range(workers)]
        for proc in procs:
            stack.callback(stop, proc)
        wait_for_workers(address, workers)
        yield address, procs


def campaign(spec: Path, out: Path, *options: str):
    return CliRunner().invoke(app, ["campaign", str(spec), "--out", str(out), *options])


def values(rows: list[dict], out: Path) -> list[dict]:
    """The rows without the timing columns, the MCAP named relative to its campaign's out."""
    return [{k: (str(Path(v).relative_to(out)) if k == "mcap" else v) for k, v in row.items() if k not in TIMING}
            for row in rows]


def assert_same_values(rows: list[dict], out: Path, reference: list[dict], reference_out: Path) -> None:
    """The rows equal the reference's but for timing; else which run and column differ, both ways."""
    got, want = values(rows, out), values(reference, reference_out)
    differing = [(w.get("run_id"), key, g.get(key), w.get(key)) for g, w in zip(got, want)
                 for key in sorted(set(g) | set(w)) if g.get(key) != w.get(key)]
    assert len(got) == len(want) and not differing, f"(run, column, here, reference): {differing}"


@pytest.fixture(scope="module")
def local_four(tmp_path_factory) -> tuple[Path, Path]:
    """The 4-run campaign as `ctm campaign` runs it on this machine: the reference."""
    tmp = tmp_path_factory.mktemp("local")
    spec = write(tmp, FOUR, "four.toml")
    result = campaign(spec, tmp / "out")
    assert result.exit_code == 0, result.output
    return spec, tmp / "out"


@pytest.mark.cluster
@pytest.mark.processes
def test_a_campaign_on_a_scheduler_and_two_workers_gives_the_local_results(tmp_path: Path, local_four) -> None:
    spec, local = local_four
    out = tmp_path / "out"
    with loopback_cluster(tmp_path) as (address, _):
        result = campaign(spec, out, "--scheduler", address)
        rows = read_csv(out / "results.csv")
        again = campaign(spec, out, "--scheduler", address)
    assert result.exit_code == 0, result.output
    assert f"Dask scheduler {address}" in result.stderr and "2 workers, 2 runs at a time" in result.stderr
    assert "run in threads" not in result.stderr
    assert "4 written by the workers (shared path), 0 sent back" in result.stderr
    assert_same_values(rows, out, read_csv(local / "results.csv"), local)
    assert [r["status"] for r in rows] == ["done"] * 4 and all(complete(Path(r["mcap"])) for r in rows)
    assert sorted(p.name for p in (out / "runs").glob("*.mcap")) == sorted(f"{r['run_id']}.mcap" for r in rows)
    assert "| OB | 2 |" in (out / "summary.md").read_text()
    assert again.exit_code == 0 and "4 reused" in again.stderr  # resumed: nothing left to run
    assert values(read_csv(out / "results.csv"), out) == [{**r, "status": "reused"} for r in values(rows, out)]


@pytest.mark.cluster
@pytest.mark.processes
def test_a_killed_worker_has_its_run_moved_to_another_and_none_is_lost_or_doubled(tmp_path: Path) -> None:
    spec = write(tmp_path, FOUR.replace("duration = 2.0", "duration = 1.0"), "four.toml")
    out = tmp_path / "out"
    with loopback_cluster(tmp_path) as (address, workers):
        run = subprocess.Popen([sys.executable, "-m", "ctm.cli", "campaign", str(spec), "--out", str(out),
                                "--scheduler", address], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        victim = running_a_run(workers, run)
        os.killpg(victim.pid, signal.SIGKILL)  # the worker, its nanny and the run's services: a machine gone
        _, stderr = run.communicate(timeout=600)
    assert run.returncode == 0, stderr
    rows = read_csv(out / "results.csv")
    assert sorted(r["run_id"] for r in rows) == sorted({r["run_id"] for r in rows}) and len(rows) == 4
    assert [r["status"] for r in rows] == ["done"] * 4 and all(complete(Path(r["mcap"])) for r in rows)
    assert len(list((out / "runs").glob("*.mcap"))) == 4


def running_a_run(workers: list[subprocess.Popen], campaign_proc: subprocess.Popen) -> subprocess.Popen:
    """The first worker seen with a run's services among its processes."""
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        assert campaign_proc.poll() is None, campaign_proc.communicate()[1]
        for proc in workers:
            if any("ctm.services.serve" in " ".join(child.cmdline()) for child in children(proc.pid)):
                return proc
        time.sleep(0.1)
    raise AssertionError("no worker started a run")


def children(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


@pytest.mark.parametrize("preload, shown", [
    ("import ctm\nctm.__version__ = '0.0.0+other'\n", "ctm 0.0.0+other"),
    ("import ctm.common.messages\nctm.common.messages.SCHEMA_HASH = '000000000000'\n", "schema 000000000000"),
])
@pytest.mark.cluster
@pytest.mark.processes
def test_workers_of_another_version_are_refused_naming_both(tmp_path: Path, preload: str, shown: str) -> None:
    other = write(tmp_path, preload, "other_version.py")  # what that worker's ctm reports
    spec = write(tmp_path, FOUR, "four.toml")
    with loopback_cluster(tmp_path, 1, "--preload", str(other)) as (address, _):
        result = campaign(spec, tmp_path / "out", "--scheduler", address)
        # A worker that joins after the check refuses each run itself.
        with Client(address, set_as_default=False) as client:
            scenario = load_scenario("paper-2link", ["duration=0.3"])
            share = Share(str(tmp_path / "no-marker"), "")
            future = client.submit(run_on_worker, "inproc", scenario, "late", str(tmp_path), share, identity())
            with pytest.raises(VersionMismatch, match=re.escape(shown)):
                future.result()
    ours = "ctm {ctm} (schema {schema})".format(**identity())
    assert result.exit_code == 2 and result.stderr.count("\n") == 1, result.output
    assert result.stderr.startswith("error: version mismatch: worker tcp://127.0.0.1:")
    assert shown in result.stderr and ours in result.stderr
    assert not list((tmp_path / "out" / "runs").glob("*.mcap"))


@pytest.mark.parametrize("argv", [["campaign", "SPEC", "--scheduler", "ADDRESS"],
                                  ["reproduce", "paper", "--out", "OUT"]])
@pytest.mark.cluster
@pytest.mark.processes
def test_an_unreachable_scheduler_is_one_line_naming_it(tmp_path: Path, argv: list[str]) -> None:
    address = f"tcp://127.0.0.1:{free_port()}"  # nobody listens there
    spec = write(tmp_path, FOUR, "four.toml")
    argv = [{"SPEC": str(spec), "ADDRESS": address, "OUT": str(tmp_path / "out")}.get(a, a) for a in argv]
    # reproduce finds the scheduler in DASK_SCHEDULER_ADDRESS, as Dask's own tools do.
    env = {**os.environ, "DASK_SCHEDULER_ADDRESS": address, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"}
    result = subprocess.run([sys.executable, "-m", "ctm.cli", *argv], env=env, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith(f"error: cannot reach the Dask scheduler at {address}: ")
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr


@pytest.mark.cluster
@pytest.mark.processes
def test_a_scheduler_without_workers_for_zenoh_runs_is_refused(tmp_path: Path) -> None:
    proc, spec = scheduler(tmp_path), write(tmp_path, FOUR, "four.toml")
    try:
        result = campaign(spec, tmp_path / "out", "--scheduler", scheduler_address(tmp_path))
    finally:
        stop(proc)
    assert result.exit_code == 2 and result.stderr.count("\n") == 1, result.output
    assert "has no worker that offers the resource 'zenoh'" in result.stderr


@needs_root
@pytest.mark.root
@pytest.mark.cluster
@pytest.mark.processes
def test_a_campaign_over_two_worker_hosts_brings_every_mcap_back(tmp_path: Path) -> None:
    """Scheduler and client on one host, a worker on each of two others, linked only to the first;
    the workers cannot see `--out`, so each MCAP comes back through Dask."""
    spec = write(tmp_path, FOUR.replace("seeds = 2", "").replace("duration = 2.0", "duration = 0.5"), "two.toml")
    local = campaign(spec, tmp_path / "local")
    assert local.exit_code == 0, local.output
    out = tmp_path / "out"
    out.mkdir()
    with star(["w0", "w1"]) as net, ExitStack() as stack:  # the scheduler's host is the star's hub
        on_hub = net.prefix("hub")
        stack.callback(stop, scheduler(tmp_path, "0.0.0.0", 8786, on_hub))
        scheduler_address(tmp_path)
        for name in net.hosts:
            prefix = [*net.prefix(name), *HIDING, str(out)]
            stack.callback(stop, worker(f"tcp://{net.router_at[name]}:8786", tmp_path / f"worker-{name}.log", prefix,
                                        daemonic=True))
        address = f"tcp://{net.router_at['w0']}:8786"
        wait_for_workers(address, 2, on_hub)
        result = subprocess.run([*on_hub, sys.executable, "-m", "ctm.cli", "campaign", str(spec), "--out", str(out),
                                 "--scheduler", address], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert "send the MCAPs back, checked by size and SHA-256: tcp://10.214." in result.stderr
    assert "0 written by the workers (shared path), 2 sent back and checked" in result.stderr
    assert "run in threads, not processes (daemonic workers" in result.stderr  # as Dask starts them
    rows = read_csv(out / "results.csv")
    assert_same_values(rows, out, read_csv(tmp_path / "local" / "results.csv"), tmp_path / "local")
    assert all(complete(Path(r["mcap"])) for r in rows)
