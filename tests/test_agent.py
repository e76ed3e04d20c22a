"""Placed runs on loopback: `ctm agent` processes (a, b, c, and solo pinned to one core) as clients of
a real router, `ctm agents` and `ctm run --on` as the operator types them, and the requests of the
agent protocol sent by hand where they must be refused.

Each agent keeps its runs' files under the module's directory (`--dir`), where every service it starts
writes its output: a service left running is found by the files it holds open there.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Iterator, Sequence

import msgspec
import numpy as np
import psutil
import pytest
import zenoh

import ctm
from ctm.common.agents import (AgentInfo, Fetch, PlacementError, Start, Stop, decode, deployment, encode, loop_refusal,
                           parse_on, place)
from ctm.common.fleet import seal_run_key
from ctm.common.keys import agent_key, agent_log_key
from ctm.common.messages import SCHEMA_HASH
from ctm.common.metrics import evaluate
from ctm.common.result import as_dict
from ctm.common.scenario import ScenarioError, load_scenario, to_json
from ctm.apps.hosts import CTM, listed, placed_run, start, terminate, wait_for_agents  # noqa: F401
from ctm.apps.inproc import run_inproc
from ctm.apps.launch import free_port
from ctm.apps.placement import Fleet
from ctm.runtime.cores import SLOTS
from ctm.runtime.log import read_log
from ctm.runtime.runkey import write_fleet_key
from ctm.runtime.transport import zenoh_config
from loaded import LOADED, RATE_HZ, sets

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
AGENTS = ("a", "b", "c")


def agent(name: str, endpoint: str, root: Path, prefix: Sequence[str] = (), cwd: Path | None = None,
          extra: Sequence[str] = ()) -> subprocess.Popen:
    """`ctm agent NAME`, a client of the router at `endpoint`, its runs under root/NAME (where
    `serving(root)` finds its services)."""
    return start([*CTM, "agent", "--name", name, "--label", f"role={name}", "--config", str(DEPLOY / "agent.json5"),
                  "--connect", endpoint, "--dir", str(root / name), *extra], root / f"{name}.log", prefix, cwd)


def serving(marker: Path) -> list[str]:
    """The service processes still running whose output goes under `marker` (on any host: namespaces
    share the process table). A service forked by a forkserver has the server's command line, not
    its own, so it is found by what it holds open: its `<service>.stderr`, in its run's folder."""
    found = []
    for proc in psutil.process_iter(["cmdline", "open_files"]):
        line = " ".join(proc.info["cmdline"] or ())
        held = [f.path for f in proc.info["open_files"] or () if f.path.endswith(".stderr")]
        if "ctm.services.serve" in line and any(path.startswith(f"{marker}{os.sep}") for path in held):
            found.append(f"{proc.pid}: {' '.join(held)}")
    return found


def none_left(marker: Path, within: float) -> list[str]:
    """Waits up to `within` s for the services naming `marker` to be gone; those still there."""
    deadline = time.monotonic() + within
    while (left := serving(marker)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


def logs(root: Path, agent_name: str) -> set[Path]:
    """The MCAPs that `agent_name`'s recorders wrote and it still holds."""
    return set((root / agent_name).glob("run-*/*.mcap"))


def ticking(root: Path, agent_name: str, old: set[Path], run: subprocess.Popen, timeout: float = 120) -> Path:
    """The MCAP that `agent_name`'s recorder is writing for `run` (none of `old`), once it has data
    in it: the run is under way."""
    deadline = time.monotonic() + timeout
    while not (found := [p for p in logs(root, agent_name) - old if p.stat().st_size > 100_000]):
        assert time.monotonic() < deadline and run.poll() is None, "the placed run never got going"
        time.sleep(0.1)
    return found[0]


def assert_metrics_equal(placed: dict, reference: dict) -> None:
    """Every metric of the reference (per-joint ones to 1e-9), and beyond it only where the log is and where it ran."""
    assert set(placed) - set(reference) == {"mcap", "placement", "rss_mb"}
    for key, value in reference.items():
        if isinstance(value, list) and value and isinstance(value[0], float):
            np.testing.assert_allclose(placed[key], value, rtol=0, atol=1e-9, err_msg=key)
        else:
            assert placed[key] == value, key


@pytest.fixture(scope="module")
def fleet_key(tmp_path_factory) -> Iterator[bytes]:
    """The fleet key of this module's agents and operator, in $CTM_FLEET_KEY for every process it starts."""
    path = tmp_path_factory.mktemp("fleet") / "fleet.key"
    key = write_fleet_key(path)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("CTM_FLEET_KEY", str(path))
        yield key


@pytest.fixture(scope="module")
def network(tmp_path_factory, fleet_key: bytes) -> Iterator[tuple[str, Path]]:
    """A router and the agents a, b, c (and solo, pinned to core 0), yielded once `ctm agents` lists them."""
    root = tmp_path_factory.mktemp("agents")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        router = start([sys.executable, str(DEPLOY / "router.py"), "--listen", endpoint], root / "router.log")
        agents = [agent(name, endpoint, root) for name in AGENTS]
        pinned = shutil.which("taskset") is not None
        if pinned:
            agents.append(agent("solo", endpoint, root, ["taskset", "-c", "0"]))
        stack.callback(terminate, [router])
        stack.callback(terminate, agents)
        wait_for_agents(endpoint, [*AGENTS, *(["solo"] if pinned else [])])
        yield endpoint, root
    assert not serving(root), "an agent left a service running when it stopped"


@pytest.mark.processes
def test_agents_are_listed_and_a_placed_run_equals_the_inprocess_run_with_its_log_here(network, tmp_path: Path) -> None:
    endpoint, root = network
    found = {entry["name"]: entry for entry in listed(endpoint)}
    assert set(AGENTS) <= set(found)
    assert all(found[name]["labels"] == {"role": name} and found[name]["version"] == ctm.__version__
               and found[name]["schema"] == SCHEMA_HASH and found[name]["cores"] >= 1 for name in AGENTS)
    out = tmp_path / "runs"
    run = subprocess.run([*placed_run(endpoint, out, "plant=a,controller=b,recorder=c", "duration=1"),
                          "--method", "PM"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    scenario = load_scenario("paper-2link", ["duration=1", "control.method=PM"])
    assert_metrics_equal(result, as_dict(evaluate(run_inproc(scenario))))
    assert result["placement"] == {"plant": "a", "controller": "b", "recorder": "c"}
    assert set(result["rss_mb"]) == {"plant", "controller", "recorder"}  # as each agent measured its service
    log = read_log(Path(result["mcap"]))
    assert Path(result["mcap"]).parent == out and log.complete and log.trace.ticks == scenario.steps
    # Brought back and checked, the log is forgotten where it was written, with all else of the run.
    assert not [p for name in AGENTS for p in (root / name).iterdir()]


def test_a_deploy_table_places_a_run_and_is_no_part_of_its_scenario(tmp_path: Path) -> None:
    placed, bare, bad = (tmp_path / f"{name}.toml" for name in ("placed", "bare", "bad"))
    placed.write_text('duration = 0.5\n[deploy]\nplant = "drive=true"\ncontroller = "b"\n')
    bare.write_text("duration = 0.5\n")
    bad.write_text("[deploy]\nplant = 3\n")
    assert deployment(str(placed), ["deploy.recorder=c"]) == {"plant": "drive=true", "controller": "b", "recorder": "c"}
    assert load_scenario(str(placed)) == load_scenario(str(bare))  # the same experiment, wherever it goes
    with pytest.raises(ScenarioError, match=r"\$\.deploy\.plant"):
        deployment(str(bad))


def test_placement_picks_by_name_or_label_and_spreads_what_it_is_not_told() -> None:
    def info(name: str, **labels: str) -> AgentInfo:
        return AgentInfo(name=name, labels=labels, version=ctm.__version__, schema=SCHEMA_HASH, host="h", cores=2,
                         load=0.0, services=[], loops=0)

    agents = [info("a", drive="true"), info("b"), info("c")]
    placed = place(parse_on(["plant=drive=true", "controller=b"]), agents, ctm.__version__, SCHEMA_HASH)
    assert {service: agent.name for service, agent in placed.items()} == {"plant": "a", "controller": "b",
                                                                          "recorder": "c"}
    with pytest.raises(PlacementError, match=r"^plant=x: no agent named x; the agents on the network are "
                                             r"a \(drive=true\), b, c$"):
        place({"plant": "x"}, agents, ctm.__version__, SCHEMA_HASH)
    with pytest.raises(PlacementError, match="agent a runs ctm 0.0.1"):
        place({}, [msgspec.structs.replace(agents[0], version="0.0.1")], ctm.__version__, SCHEMA_HASH)
    assert loop_refusal("a", "controller", "r", "realtime", ["r/plant"], 2) == ""
    assert "needs a core of its own" in loop_refusal("a", "controller", "r", "realtime", ["r/plant"], 1)
    assert loop_refusal("a", "recorder", "r", "realtime", ["r/plant"], 1) == ""


@pytest.mark.processes
def test_an_agent_that_is_not_there_is_one_line_naming_those_that_are(network, tmp_path: Path) -> None:
    endpoint, _ = network
    out = subprocess.run(placed_run(endpoint, tmp_path, "plant=nowhere", "duration=0.5"), capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "plant=nowhere: no agent named nowhere; the agents on the network are a (role=a), b (role=b), c (role=c)" \
        in out.stderr
    assert not list(tmp_path.iterdir())


def refusal(fleet: Fleet, key: str, payload: bytes) -> str:
    """The error reply to one request, sealed with the fleet key (the test fails if it was carried
    out, or got no answer)."""
    (reply,) = fleet.replies(fleet.send(key, payload, 60))
    assert reply[0] is None, f"{key} was carried out"
    return reply[1]


@pytest.mark.processes
def test_an_agent_refuses_malformed_or_unfit_requests_saying_why_and_lives_on(network, fleet_key: bytes) -> None:
    endpoint, root = network
    scenario = load_scenario("paper-2link", ["duration=0.5"])
    good = Start(run="by-hand", service="plant", scenario=to_json(scenario), version=ctm.__version__,
                 sealed_key=seal_run_key(fleet_key, bytes(32), "a", "by-hand", "plant"), schema=SCHEMA_HASH)
    unstable = load_scenario("paper-2link", ["control.wc=2000"])
    with zenoh.open(zenoh_config(connect=[endpoint], env={})) as session:
        fleet = Fleet(session, fleet_key)
        start, stop = agent_key("a", "start"), agent_key("a", "stop")
        assert "malformed Start request" in refusal(fleet, start, b"\xc1 not msgpack")
        assert "`$.service`" in refusal(fleet, start, encode(msgspec.structs.replace(good, service="sh")))
        assert "`$.sealed_key`" in refusal(fleet, start, encode(msgspec.structs.replace(good, sealed_key=b"short")))
        # A drive named by module:Class is never imported unless the agent's own --allow-drive names it.
        assert "agent a does not load drive os:system" in refusal(fleet, start, encode(msgspec.structs.replace(
            good, scenario=to_json(load_scenario("paper-2link", ["plant.drive=os:system"])))))
        assert "run id '../x'" in refusal(fleet, start, encode(msgspec.structs.replace(good, run="../x")))
        assert "refuses the scenario of run by-hand: " in refusal(fleet, start, encode(
            msgspec.structs.replace(good, scenario=b'{"duration": -1}')))
        assert "stability check" in refusal(fleet, start, encode(msgspec.structs.replace(
            good, scenario=to_json(unstable))))
        assert "unknown drive 'nodrive'" in refusal(fleet, start, encode(msgspec.structs.replace(
            good, scenario=to_json(load_scenario("paper-2link", ["plant.drive=nodrive"])))))
        assert "the request comes from ctm 0.0.1" in refusal(fleet, start, encode(
            msgspec.structs.replace(good, version="0.0.1")))
        # No requester holds ctm/alive/launcher/by-hand: nobody would be there to stop the plant.
        assert "no requester holds ctm/alive/launcher/by-hand" in refusal(fleet, start, encode(good))
        assert "malformed Stop request" in refusal(fleet, stop, encode(Fetch(offset=0)))
        assert "holds no recorder of run by-hand" in refusal(fleet, agent_log_key("a", "by-hand"),
                                                             encode(Fetch(offset=0)))
        ((info, _),) = fleet.replies(fleet.send(agent_key("a", "info"), b"", 30))  # and it is still there
        assert decode(AgentInfo, info).services == []
        ((stopped, _),) = fleet.replies(fleet.send(stop, encode(Stop(run="by-hand", forget=True)), 30))
        assert stopped is not None  # stopping what is not there is no error
    assert not serving(root)


@pytest.mark.processes
def test_ctm_bench_on_agents_measures_the_deployments_loop_and_each_services_memory_there(network) -> None:
    endpoint, _ = network
    run = subprocess.run([*CTM, "bench", "--scenario", "paper-2link", "--seconds", "1", "--json", "--on",
                          "plant=a,controller=b,recorder=c", "--connect", endpoint, *sets(*LOADED)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    loop = json.loads(run.stdout)["loop"]
    assert loop["placement"] == {"plant": "a", "controller": "b", "recorder": "c"}
    # The figures are the machine's (two cores, shared): what must hold is that the placed loop ran to
    # its end, counted what it missed, and came with its baseline and each service's memory.
    steps = round(RATE_HZ)  # at the rate of tests/loaded.py: at 1 kHz, beside two busy loops, it stopped at tick 63
    assert loop["steps"] == steps and loop["outcome"] != "aborted" and 0 <= loop["gateway"]["missed"] <= steps
    assert set(loop["rss_mb"]) == {"plant", "controller", "recorder"} and all(mb > 10 for mb in loop["rss_mb"].values())
    assert loop["rtt_us"]["p50"] > 0 and loop["baseline_rtt_us"]["p50"] > 0 and "misses" in loop["verdict"]


@pytest.mark.processes
@pytest.mark.realtime
def test_a_second_realtime_loop_is_refused_where_the_cores_cannot_hold_it(network, tmp_path: Path) -> None:
    endpoint, root = network
    if shutil.which("taskset") is None:
        pytest.skip("needs taskset to pin an agent to one core")
    out = subprocess.run([*placed_run(endpoint, tmp_path, "plant=solo,controller=solo,recorder=c", "duration=2"),
                          "--mode", "realtime"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 2, out.stderr
    assert "agent solo cannot take the controller of realtime run" in out.stderr
    assert "/plant) on 1 core, and each realtime plant or controller needs a core of its own" in out.stderr
    assert none_left(root, 30) == []  # the plant it had taken was stopped


@pytest.mark.processes
def test_the_agents_stop_a_placed_run_whose_requester_dies(network, tmp_path: Path) -> None:
    endpoint, root = network
    old = logs(root, "c")
    run = start(placed_run(endpoint, tmp_path, "plant=a,controller=b,recorder=c", "duration=60"), tmp_path / "run.log")
    try:
        mcap = ticking(root, "c", old, run)
        assert len(serving(root)) == 3  # what none_left waits for below is there to be found
        run.kill()  # no goodbye: only its token goes
        run.wait()
        assert none_left(root, 60) == []
    finally:
        terminate([run])
    # Stopped, not killed: the recorder finalised its log, which its agent keeps (nobody took it).
    log = read_log(mcap)
    assert log.complete and 0 < log.trace.ticks < 60_000


@pytest.mark.processes
@pytest.mark.realtime
def test_a_drive_known_only_where_the_plant_runs_is_checked_there_and_its_failure_comes_back(
        network, tmp_path: Path) -> None:
    """An agent started where toy_drives.py is (as a drive's module is on the drive's machine only):
    it accepts the drive this machine does not have (its own --allow-drive names it), whose bus
    fails at its 200th write; the plant's last lines come back through the agent, quoted by the
    run, which stops the rest."""
    endpoint, root = network
    tests = Path(__file__).resolve().parent
    drive = agent("rig", endpoint, root, cwd=tests, extra=["--allow-drive", "toy_drives:Faulty"])
    try:
        wait_for_agents(endpoint, ["rig"])
        # At a rate a loaded machine holds, with a patient watchdog: the failure, not a watchdog trip
        # before it (as at 1 kHz on CI's machine once), is what the run must end on.
        out = subprocess.run([*placed_run(endpoint, tmp_path, "plant=rig", "duration=5", "plant.drive=toy_drives:Faulty",
                                          *LOADED), "--mode", "realtime"],
                             capture_output=True, text=True, timeout=300, cwd=tmp_path)
    finally:
        terminate([drive])
    result = json.loads(out.stdout)
    assert out.returncode == 3 and result["outcome"] == "aborted" and result["failed"]["plant"] == 1, out.stderr
    assert "plant exited with 1:\n    (on agent rig)\n" in result["failure"] and "bus off" in result["failure"]
    assert read_log(Path(result["mcap"])).complete and none_left(root, 30) == []


@pytest.mark.processes
def test_an_agent_stopped_mid_run_stops_its_services_and_the_run_says_so(network, tmp_path: Path) -> None:
    endpoint, root = network
    brain = agent("brain", endpoint, root)
    try:
        wait_for_agents(endpoint, ["brain"])
        old = logs(root, "c")
        run = start(placed_run(endpoint, tmp_path, "plant=a,controller=brain,recorder=c", "duration=60"),
                    tmp_path / "run.log")
        ticking(root, "c", old, run)
        brain.terminate()
        assert brain.wait(timeout=60) == 0
        assert run.wait(timeout=120) == 3, (tmp_path / "run.log").read_text()
    finally:
        terminate([brain, run])
    assert none_left(root, 30) == []
    (mcap,) = tmp_path.glob("*.mcap")
    assert "the controller of run" in [e for e in read_log(mcap).events if e["kind"] == "aborted"][-1]["detail"]


def lockable(path: Path) -> bool:
    with open(path) as file:
        try:
            fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
    return True


@pytest.mark.processes
def test_sigterm_to_a_local_run_stops_its_services_and_leaves_no_scratch_directory(tmp_path: Path) -> None:
    scratch, out = tmp_path / "tmp", tmp_path / "runs"
    scratch.mkdir()
    run = subprocess.Popen([*CTM, "run", "paper-2link", "--set", "duration=60", "--out", str(out), "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env={**os.environ, "TMPDIR": str(scratch)})
    try:
        deadline = time.monotonic() + 120
        while not any(p.stat().st_size > 100_000 for p in out.glob("*.mcap")):
            assert run.poll() is None, f"ctm run ended early: {run.communicate()[1]}"
            assert time.monotonic() < deadline, "ctm run wrote no 100 kB of log in 120 s"
            time.sleep(0.1)
        run.send_signal(signal.SIGTERM)
        stdout, stderr = run.communicate(timeout=60)
    finally:
        terminate([run])
    assert run.returncode == 128 + signal.SIGTERM, stderr
    slots = scratch / SLOTS.name  # the machine's chain slots (ctm/runtime/cores.py) outlive runs, but none is held
    assert serving(scratch) == [] and [path for path in scratch.iterdir() if path != slots] == []
    assert [slot.name for slot in slots.glob("*.*") if not lockable(slot)] == []
    result = json.loads(stdout)
    assert result["signal"] == signal.SIGTERM and read_log(Path(result["mcap"])).complete
