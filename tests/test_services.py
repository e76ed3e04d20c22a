"""The distributed run: plant, controller and recorder as real OS processes over Zenoh on loopback.

Each run starts three Python processes (about two seconds of imports each on a small machine), so
the runs are short and the assertions per run many.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from pathlib import Path
from typing import Callable, Iterator

import msgspec
import numpy as np
import pytest
import zenoh

from ctm.common.auth import seal, verify
from ctm.common.keys import rearm_key, scenario_key
from ctm.apps.arm import parser as arm_parser, rearm
from ctm.apps.inproc import run_inproc
from ctm.common.messages import CODECS, Torque
from ctm.common.loop import ControllerSide
from ctm.common.metrics import evaluate
from ctm.common.result import RunResult
from ctm.common.robots import load_robot
from ctm.common.scenario import Scenario, ScenarioError, from_json, load_scenario, to_json
from ctm.common.setup import gateway_of
from ctm.apps.launch import (SOCKET_PATH_MAX, LaunchError, Services, commands, free_port, local_endpoint,
                             run_distributed)
from ctm.runtime.cores import available
from ctm.runtime.log import read_log
from ctm.runtime.runkey import read_key, write_key
from ctm.runtime.transport import BATCH_TICKS, open_node, zenoh_config
from ctm.services.recorder.service import NICENESS
from loaded import LOADED, RATE_HZ, sets
from test_transport import state

TICK_KINDS = ("state", "torque", "telemetry", "truth")
PATIENT_WATCHDOG = ("gateway.watchdog_misses=200", "gateway.watchdog_timeout=0.2")
FIELDS = ("q", "dq", "q_d", "q_hat", "dq_hat", "u", "u_psi", "tau", "tau_applied", "tau_d")


def assert_reproduces_inproc(result: RunResult, scenario) -> None:
    log = read_log(Path(result.mcap))
    reference = run_inproc(scenario)
    assert log.complete, log.warning
    assert log.counts == {**{kind: scenario.steps for kind in TICK_KINDS}, "event": 2}, "one of each per tick"
    for field in FIELDS:
        np.testing.assert_allclose(getattr(log.trace, field), getattr(reference, field), rtol=0, atol=1e-9,
                                   err_msg=field)
    assert msgspec.structs.replace(result, mcap=None, rss_mb={}, cpu={}, ticks_per_s=None) == evaluate(reference)


@pytest.mark.processes
def test_two_lockstep_runs_at_once_each_reproduce_the_inprocess_run(tmp_path: Path) -> None:
    """paper-2link and paper-panda6 side by side on one machine: each log holds one message of
    each kind per tick and the in-process run's numbers, so nothing crossed from one run to the other."""
    scenarios = [load_scenario(name, ["duration=0.5"]) for name in ("paper-2link", "paper-panda6")]
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda s: run_distributed(s, tmp_path, progress=False), scenarios))
    assert len({Path(r.mcap) for r in results}) == 2 and all(Path(r.mcap).parent == tmp_path for r in results)
    for result, scenario in zip(results, scenarios):
        assert_reproduces_inproc(result, scenario)
    if len(available()) >= 2:  # each run's plant and controller on one processor, its recorder on the others
        for result in results:
            chain = result.cpu["plant"].cpus
            assert result.cpu["controller"].cpus == chain and len(chain) == 1
            assert result.cpu["recorder"].cpus == sorted(available() - set(chain))


def test_a_local_lockstep_run_links_over_a_unix_socket_of_its_own_a_realtime_one_over_loopback(tmp_path: Path) -> None:
    assert local_endpoint(tmp_path, "lockstep") == f"unixsock-stream/{tmp_path.resolve()}/plant.sock"
    assert local_endpoint(tmp_path, "realtime").startswith("tcp/127.0.0.1:")
    deep = tmp_path.resolve() / ("d" * (SOCKET_PATH_MAX - len(str(tmp_path.resolve())) - len("//plant.sock")))
    assert len(str(deep / "plant.sock")) == SOCKET_PATH_MAX
    assert local_endpoint(deep, "lockstep") == f"unixsock-stream/{deep}/plant.sock"
    assert local_endpoint(deep.parent / f"{deep.name}d", "lockstep").startswith("tcp/127.0.0.1:")  # a byte more


@pytest.mark.realtime
@pytest.mark.processes
def test_realtime_run_reports_round_trips_and_misses(tmp_path: Path) -> None:
    ticks = 500  # at the rate of tests/loaded.py, with its patient watchdog: at 1 kHz, beside two busy loops, it tripped
    out = subprocess.run([sys.executable, "-m", "ctm.cli", "run", "paper-panda6", "--mode", "realtime",
                          *sets(*LOADED, f"duration={ticks / RATE_HZ:g}"), "--out", str(tmp_path), "--json"],
                         capture_output=True, text=True, timeout=90)
    result = json.loads(out.stdout)
    # A loaded machine may miss more than the 1 % a run may miss and still be `ok`: it says so.
    assert result["outcome"] in ("ok", "degraded") and out.returncode == (0 if result["outcome"] == "ok" else 3)
    assert result["mode"] == "realtime" and isinstance(result["gateway"]["missed"], int)
    assert 0 < result["rtt_us"]["p50"] <= result["rtt_us"]["p99"] <= result["rtt_us"]["max"]
    log = read_log(Path(result["mcap"]))
    # Realtime drops a message rather than stall the loop on a full queue: rare on loopback.
    lost = ticks - log.trace.ticks
    assert 0 <= lost <= 5 and log.counts["state"] <= ticks
    end = next(e for e in log.events if e["kind"] == "end")
    # The last State is sent before its tick's miss can be counted: the end Event has the full count.
    missed = end["counts"].get("missed", 0)
    assert log.trace.misses <= result["gateway"]["missed"] == missed
    # A miss has no round trip; a tick lost from the log takes its State's round trip with it.
    no_round_trip = int(np.isnan(log.trace.rtt_us[1:]).sum())
    assert no_round_trip <= missed <= no_round_trip + lost


@pytest.mark.processes
def test_malformed_messages_are_counted_and_reported_not_fatal(tmp_path: Path) -> None:
    scenario = load_scenario("paper-2link", ["duration=3"])
    endpoint, run = f"tcp/127.0.0.1:{free_port()}", f"malformed-{time.time_ns()}"
    key_file = write_key_file(tmp_path, run)
    with ThreadPoolExecutor(1) as pool:
        future = pool.submit(run_distributed, scenario, tmp_path, progress=False, run_id=run, endpoint=endpoint,
                             key_file=key_file)
        # Join the run with its key (a buggy controller, say) and feed the plant and the controller
        # malformed messages.
        with open_node("injector", run, "lockstep", zenoh_config(connect=[endpoint], env={}), read_key(key_file, run)) as node:
            node.wait_for(["plant", "controller", "recorder"], 60.0)  # the recorder logs the rejections
            # An outsider (a controller written without ctm, say) gets the run's scenario from the plant.
            (reply,) = node.session.get(scenario_key(run, "plant"), timeout=10.0)
            assert from_json(reply.ok.payload.to_bytes()) == scenario
            torques, states = node.publisher("torque"), node.publisher("state")
            torques.put(b"\xc1 not a torque")
            torques.put(CODECS["torque"].encode(Torque(seq=10**6, t=0.0, tau=[float("nan")])))
            states.put(b"\xc1 not a state")
            states.put(CODECS["state"].encode(state(10**6, [float("nan")])))  # one joint of two
            states.put(CODECS["state"].encode(state(10**6 + 1, [float("nan"), 0.0])))
            result = future.result(timeout=120)
    log = read_log(Path(result.mcap))
    assert log.trace.ticks == scenario.steps
    rejected = [e for e in log.events if e["kind"] == "rejected"]
    assert sum(e["source"] == "plant" for e in rejected) == 2
    assert sorted(e["detail"].split(":")[0] for e in rejected if e["source"] == "controller") == [
        "State 1000000", "State 1000001", "undecodable state"]
    end = next(e for e in log.events if e["kind"] == "end")
    assert end["counts"]["rejected"] == 2


def write_key_file(folder: Path, run: str) -> Path:
    """A key of run `run` for services started by hand, as `ctm key` makes one."""
    write_key(folder / "run.key", run)
    return folder / "run.key"


def plant_and_recorder(folder: Path, scenario: Scenario, run: str, peer_timeout: float) -> tuple[Services, str, Path, Path]:
    """ctm's plant and recorder of `scenario` started by hand, for a controller of a test's own: the
    services, the plant's endpoint, the log's path and the run's key file."""
    spec, endpoint, mcap = folder / "scenario.json", f"tcp/127.0.0.1:{free_port()}", folder / "run.mcap"
    spec.write_bytes(to_json(scenario))
    key_file = write_key_file(folder, run)
    argv = commands(spec, run, mcap, endpoint, peer_timeout, key_file)
    return Services({name: argv[name] for name in ("plant", "recorder")}, folder), endpoint, mcap, key_file


@pytest.mark.processes
def test_service_without_peers_exits_with_a_clear_message(tmp_path: Path) -> None:
    started = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "ctm.cli", "serve", "controller", "paper-2link", "--run", "lonely",
                          "--peer-timeout", "1", "--connect", f"tcp/127.0.0.1:{free_port()}",
                          "--key-file", str(write_key_file(tmp_path, "lonely"))],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "no plant for run lonely within 1 s" in out.stderr
    assert time.monotonic() - started < 20  # imports, then the one second


@pytest.mark.processes
def test_a_controller_given_another_scenario_is_refused_before_tick_0_naming_the_field(tmp_path: Path) -> None:
    """Services started by hand, the controller with another method: all three refuse to start the
    run, each naming the field and both values; nothing was run."""
    endpoint, key = f"tcp/127.0.0.1:{free_port()}", write_key_file(tmp_path, "two-minds")
    shared = ["paper-2link", "--run", "two-minds", "--key-file", str(key), "--peer-timeout", "30"]
    sets = {"plant": ["--listen", endpoint], "controller": ["--connect", endpoint, "--set", "control.method=OB"],
            "recorder": ["--connect", endpoint, "--out", str(tmp_path / "two-minds.mcap")]}
    procs = {name: subprocess.Popen([sys.executable, "-m", "ctm.services.serve", name, *shared, *extra],
                                    stderr=subprocess.PIPE, text=True) for name, extra in sets.items()}
    errors = {name: proc.communicate(timeout=90)[1] for name, proc in procs.items()}
    assert procs["controller"].returncode == 2, errors
    assert "$.control.method: 'OB' here, 'PM' in the plant" in errors["controller"]
    assert procs["plant"].returncode == 2 and "$.control.method: 'PM' here, 'OB' in the controller" in errors["plant"]
    assert len(errors["plant"].strip().splitlines()) == 1
    assert not (tmp_path / "two-minds.mcap").exists() or read_log(tmp_path / "two-minds.mcap").trace.ticks == 0


def test_a_bad_scenario_is_refused_before_any_service_starts(tmp_path: Path) -> None:
    unstable = load_scenario("paper-2link", ["duration=0.5", "control.wc=2000"])
    with pytest.raises(ScenarioError, match="stability check"):
        run_distributed(unstable, tmp_path, progress=False)
    assert not list(tmp_path.iterdir())


@pytest.mark.processes
def test_a_failing_service_stops_the_run_and_is_quoted(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Skip the launcher's own check, so that the controller process meets the bad gains itself.
    monkeypatch.setattr("ctm.apps.launch.validate", lambda scenario: None)
    unstable = load_scenario("paper-2link", ["duration=0.5", "control.wc=2000"])
    with pytest.raises(LaunchError, match=r"controller exited with 2:\n.*stability check"):
        run_distributed(unstable, tmp_path, progress=False)


@contextmanager
def started_run(tmp_path: Path, run: str, scenario, until_tick: int,
                endpoint: str | None = None) -> Iterator[tuple[Services, Path]]:
    """The run's three services, started by hand and yielded once the plant is past `until_tick`."""
    mcap = tmp_path / f"{run}.mcap"
    with tempfile.TemporaryDirectory() as scratch:
        spec = Path(scratch) / "scenario.json"
        spec.write_bytes(to_json(scenario))
        endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        services = Services(commands(spec, run, mcap, endpoint, 30.0, write_key_file(tmp_path, run)), Path(scratch))
        try:
            deadline = time.monotonic() + 60
            while services.tick < until_tick and time.monotonic() < deadline and not services.failed():
                time.sleep(0.01)
            yield services, mcap
        finally:
            services.stop()


def stop_controller_for(services: Services, seconds: float) -> None:
    """SIGSTOP, then SIGCONT: well inside the 1 s liveliness lease, the controller is hung, not gone."""
    services.procs["controller"].send_signal(signal.SIGSTOP)
    time.sleep(seconds)
    services.procs["controller"].send_signal(signal.SIGCONT)


def assert_all_end_cleanly(services: Services) -> None:
    codes = {name: services.procs[name].wait(timeout=60) for name in ("plant", "controller", "recorder")}
    assert set(codes.values()) == {0}, "\n".join(f"{name} {code}:\n{services.tail(name)}" for name, code in codes.items())


LONG = ("duration=60",)  # a lockstep run that lasts until the test has done its harm


@pytest.mark.processes
def test_recorder_finalises_its_log_on_sigterm(tmp_path: Path) -> None:
    scenario = load_scenario("paper-2link", LONG)
    with started_run(tmp_path, "cut-short", scenario, 300) as (services, mcap):
        services.procs["recorder"].send_signal(signal.SIGTERM)
        assert services.procs["recorder"].wait(timeout=20) == 143
        assert services.procs["plant"].wait(timeout=20) == 1  # its required recorder went away
        assert "the recorder of run cut-short went away" in services.stderr["plant"].read_text()
    log = read_log(mcap)
    # The recorder may trail the plant's progress line by a few ticks (297 at tick 300 with both
    # cores hogged): what it had is all there, from the first tick on, with no hole.
    assert log.complete and 200 <= log.trace.ticks < scenario.steps
    assert np.array_equal(log.trace.seq, np.arange(log.trace.ticks))


@pytest.mark.processes
def test_a_killed_recorder_leaves_a_log_readable_up_to_its_last_flush(tmp_path: Path) -> None:
    scenario = load_scenario("paper-2link", LONG)
    with started_run(tmp_path, "no-scribe", scenario, 1500) as (services, mcap):
        services.procs["recorder"].kill()  # SIGKILL: no footer, no summary, the open chunk lost
        assert services.procs["plant"].wait(timeout=20) == 1
        assert "the recorder of run no-scribe went away" in services.stderr["plant"].read_text()
    log = read_log(mcap)
    assert not log.complete and "truncated" in log.warning
    # ~6000 messages in by tick 1500, a chunk ended every 1000: all but the last few hundred ticks.
    assert 500 <= log.trace.ticks < scenario.steps
    assert np.array_equal(log.trace.seq, np.arange(log.trace.ticks))


@pytest.mark.processes
def test_a_killed_controller_aborts_the_run_and_the_log_keeps_every_tick_until_then(tmp_path: Path) -> None:
    scenario = load_scenario("paper-2link", LONG)
    with started_run(tmp_path, "no-brain", scenario, 300) as (services, mcap):
        services.procs["controller"].kill()  # SIGKILL: no goodbye, only its liveliness token vanishes
        assert services.procs["plant"].wait(timeout=20) == 1
        assert "the controller of run no-brain went away" in services.stderr["plant"].read_text()
        assert services.procs["recorder"].wait(timeout=20) == 1  # it reports the abort, after finalising
    log = read_log(mcap)
    assert log.complete and 300 <= log.trace.ticks < scenario.steps
    assert [e["kind"] for e in log.events if e["source"] == "plant"][-1] == "aborted"
    # Every tick the plant made is logged, up to the State the controller died answering. What the
    # controller sent goes to the recorder in Batches in lockstep: the log lacks at most the Batch it
    # had not sent when it was killed, and the last tick's.
    assert log.counts["truth"] == log.counts["state"] - 1
    for controller_count in (log.counts["torque"], log.counts["telemetry"], log.trace.ticks):
        assert log.counts["truth"] - 1 - BATCH_TICKS <= controller_count <= log.counts["truth"]
    # `ctm evaluate` calls it aborted, says why, and counts from the aborted Event, not the last State.
    evaluated = subprocess.run([sys.executable, "-m", "ctm.cli", "evaluate", str(mcap), "--json"],
                               capture_output=True, text=True, timeout=60)
    result, aborted = json.loads(evaluated.stdout), [e for e in log.events if e["kind"] == "aborted"][-1]
    assert evaluated.returncode == 3 and result["outcome"] == "aborted"
    # The reason counts the log's ticks where it holds fewer than the plant ran (the last may be in flight).
    said = f"the plant aborted the run at tick {aborted['seq']}: the controller of run no-brain went away"
    assert result["reason"] in (said, f"{said} (the log holds {log.trace.ticks} of its ticks)"), result["reason"]
    assert result["closing"]["kind"] == "aborted" and result["closing"]["seq"] == aborted["seq"]
    assert all(result["gateway"][key] == value for key, value in aborted["counts"].items())


@pytest.mark.processes
def test_services_run_as_clients_of_a_router_with_the_deploy_configs(tmp_path: Path) -> None:
    """The across-machines layout, on loopback: deploy/router.py and three clients."""
    deploy = Path(__file__).resolve().parent.parent / "deploy"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, str(deploy / "router.py"), "--listen", endpoint],
                              stdout=subprocess.DEVNULL)
    mcap = tmp_path / "routed.mcap"
    extra, key_file = {"recorder": ["--out", str(mcap)]}, write_key_file(tmp_path, "routed")
    try:
        clients = {name: subprocess.Popen([sys.executable, "-m", "ctm.services.serve", name, "paper-2link", "--run", "routed",
                                           "--set", "duration=0.5", "--config", str(deploy / f"{name}.json5"),
                                           "--connect", endpoint, "--key-file", str(key_file), *extra.get(name, [])],
                                          stderr=subprocess.PIPE, text=True)
                   for name in ("plant", "controller", "recorder")}
        for name, proc in clients.items():
            assert proc.wait(timeout=90) == 0, f"{name}: {proc.stderr.read()}"
    finally:
        router.terminate()
        router.wait(timeout=10)
    assert read_log(mcap).counts == {**{kind: 500 for kind in TICK_KINDS}, "event": 2}


@pytest.mark.processes
@pytest.mark.realtime
def test_a_hung_controller_trips_the_watchdog_into_the_safe_state_in_realtime(tmp_path: Path) -> None:
    """SIGSTOP the controller for 0.5 s of a realtime run: the watchdog (here 200 misses or 0.2 s,
    so that a busy machine's ordinary streaks cannot trip it) puts the gateway in the safe state,
    it holds gravity compensation plus damping from then on, and the run still ends cleanly."""
    scenario = load_scenario("paper-2link", ["duration=3", "clock.mode=realtime", *PATIENT_WATCHDOG])
    with started_run(tmp_path, "hung", scenario, 1000) as (services, mcap):
        stop_controller_for(services, 0.5)
        assert_all_end_cleanly(services)
    log = read_log(mcap)
    trips = [e for e in log.events if e["kind"] == "watchdog"]
    assert len(trips) == 1 and "without a valid torque" in trips[0]["detail"]
    result = evaluate(log.trace, complete=log.complete)
    assert result.outcome == "safe-state" and result.gateway.watchdog == 1 and "watchdog tripped" in result.reason
    assert result.gateway.max_consecutive_misses >= 200  # 0.2 s without a valid torque, at 1 kHz
    end = next(e for e in log.events if e["kind"] == "end")
    assert end["counts"]["watchdog"] == 1 and end["counts"]["missed"] >= scenario.gateway.watchdog_misses
    # After the trip the applied torque is the safe one, whatever the controller asked for: the
    # simulator holds the position where the hold began.
    robot, trace = load_robot("two-link"), log.trace
    after = np.flatnonzero(trace.seq >= trips[0]["seq"])
    plant = scenario.plant
    safe = [robot.gravity(trace.q[i]) + plant.safe_stiffness * (trace.q[after[0]] - trace.q[i])
            - plant.safe_damping * trace.dq[i] for i in after]
    np.testing.assert_allclose(trace.tau_applied[after], safe, atol=1e-12)
    assert not np.allclose(trace.tau_applied[after], trace.tau[after])


def sealed_answer(key: bytes, body: dict, asked: list) -> Callable[[zenoh.Query], None]:
    """A plant's answer to `ctm arm` as the wire contract has it: `body`, sealed with the query's
    counter; the queries' origins go into `asked`."""
    channel = rearm_key("late")

    def answer(query: zenoh.Query) -> None:
        origin = verify(key, channel, query.payload.to_bytes(), query.attachment.to_bytes())
        asked.append(origin)
        if origin is not None:
            query.reply(channel, json.dumps(body).encode(),
                        attachment=seal(key, channel, "plant", origin.counter, json.dumps(body).encode()))
    return answer


@pytest.mark.processes
def test_ctm_arm_asks_until_the_plant_is_known_and_takes_only_its_sealed_answer(tmp_path: Path) -> None:
    endpoint, key_file = f"tcp/127.0.0.1:{free_port()}", write_key_file(tmp_path, "late")
    key, asked = read_key(key_file, "late"), []
    arm = [sys.executable, "-m", "ctm.cli", "arm", "late", "--connect", endpoint, "--key-file", str(key_file)]
    with zenoh.open(zenoh_config(listen=[endpoint], env={})) as plant_side:
        process = subprocess.Popen([*arm, "--timeout", "30"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while not list(plant_side.info.peers_zid()) and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.5)  # its first get has found no queryable by now: a single get would have failed
        # A stranger answers first, without the key: its "re-armed" is not taken.
        stranger = plant_side.declare_queryable(rearm_key("late"), lambda query: query.reply(
            query.key_expr, json.dumps({"rearmed": True, "tick": 0, "detail": "re-armed at tick 0"}).encode()))
        answer = plant_side.declare_queryable(rearm_key("late"), sealed_answer(
            key, {"rearmed": True, "tick": 1234, "detail": "re-armed at tick 1234"}, asked))
        out, err = process.communicate(timeout=60)
        answer.undeclare(), stranger.undeclare()
        # Nothing to re-arm, and a key file of another run: said so, exit 1 and 2.
        answer = plant_side.declare_queryable(rearm_key("late"), sealed_answer(
            key, {"rearmed": False, "tick": 99, "detail": "the run is over (ended at tick 99)"}, asked))
        over = subprocess.run([*arm, "--timeout", "30"], capture_output=True, text=True, timeout=60)
        answer.undeclare()
    assert process.returncode == 0 and out == "late: re-armed at tick 1234\n", err
    assert over.returncode == 1 and "late: not re-armed: the run is over (ended at tick 99)" in over.stderr
    assert asked and all(origin is not None and origin.sender == "arm" for origin in asked)
    other = subprocess.run([sys.executable, "-m", "ctm.cli", "arm", "late", "--key-file",
                            str(write_key_file(tmp_path / "other", "other"))], capture_output=True, text=True, timeout=60)
    assert other.returncode == 2 and "is the key of run other, not of run late" in other.stderr


def arm_here(*argv: str) -> tuple[int, str, str]:
    """`ctm arm ARGV`'s request in this process, at normal priority: its exit code, stdout and stderr."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = rearm(arm_parser().parse_args(list(argv)))
    return code, out.getvalue(), err.getvalue()


@pytest.mark.processes
@pytest.mark.realtime
def test_ctm_arm_takes_a_tripped_gateway_out_of_the_safe_state_and_the_controller_resumes_bumpless(
        tmp_path: Path) -> None:
    # 25 s at the rate of tests/loaded.py outlast three `ctm arm` requests, made here in the test's
    # process: as processes, each spent seconds starting Python on a loaded machine (three took more
    # than the run's 25 s beside three other test workers). A 0.2 s watchdog is tripped by the 0.5 s
    # stop, never by this busy machine's ordinary streaks of misses.
    scenario = load_scenario("paper-2link", ["duration=25", "clock.mode=realtime", f"clock.rate={RATE_HZ:g}",
                                             *PATIENT_WATCHDOG])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # A timeout longer than the run's: an answer ends the wait at once, and there must be one.
    arm = ["rearmed", "--connect", endpoint, "--timeout", "20", "--key-file", str(tmp_path / "run.key")]
    with started_run(tmp_path, "rearmed", scenario, round(2.5 * RATE_HZ), endpoint) as (services, mcap):
        policies = {name: os.sched_getscheduler(proc.pid) for name, proc in services.procs.items()}
        recorder = services.procs["recorder"].pid
        niceness = {int(tid): os.getpriority(os.PRIO_PROCESS, int(tid)) for tid in os.listdir(f"/proc/{recorder}/task")}
        code, _, said = arm_here(*arm)
        assert code == 1 and "not in the safe state" in said
        stopped_at = services.tick  # the reference has settled (its quintic lasts 2 s)
        stop_controller_for(services, 0.5)
        # A stranger with a key of its own (made for this run id) is refused; the plant stays safe.
        code, _, said = arm_here(*arm[:-1], str(write_key_file(tmp_path / "stranger", "rearmed")))
        assert code == 1 and "none sealed with the key in" in said, said
        code, armed, said = arm_here(*arm)
        assert code == 0 and "re-armed at tick" in armed, said
        assert_all_end_cleanly(services)
    log = read_log(mcap)
    kinds = [e["kind"] for e in log.events if e["source"] == "plant"]
    assert kinds.index("watchdog") < kinds.index("refused") < kinds.index("rearmed")
    rearmed_event = next(e for e in log.events if e["kind"] == "rearmed")
    said = armed.split(": ", 1)[1].strip()  # "re-armed at tick K": the tick of the Event
    assert rearmed_event["detail"].startswith(f"{said}, asked by ") and "(ctm arm, pid" in rearmed_event["detail"]
    # Back under control: from the next tick on, each Torque that arrives in time (its round trip
    # was measured) is applied, held by one tick, through the gateway's torque and rate clamps,
    # which shape the catch-up from the safe torque (up to ~0.8 s seen). A late one is held by
    # contract: those ticks prove nothing either way, and on a loaded machine they are many.
    rearmed = next(e["seq"] for e in log.events if e["kind"] == "rearmed")
    tripped = next(e["seq"] for e in log.events if e["kind"] == "watchdog")
    trace = log.trace
    in_time = trace.seq[np.isfinite(trace.rtt_us)]
    after, while_safe = in_time[in_time > rearmed], in_time[(in_time > tripped) & (in_time <= rearmed)]
    assert after.size >= 500, f"re-armed at tick {rearmed} of {scenario.steps}, {after.size} torques in time after"
    robot = load_robot("two-link")
    limits = gateway_of(scenario, robot, trace.q[0], robot.torque_limit).limits
    commanded = dict(zip(trace.seq, trace.tau))
    applied = dict(zip(trace.seq, trace.tau_applied))

    def follows_the_controller(seq: int) -> bool:
        through = limits.clamp(commanded.get(seq - 1, np.nan), applied.get(seq - 1, np.nan), scenario.period)
        return np.allclose(applied[seq], through)

    assert np.mean([follows_the_controller(s) for s in while_safe]) < 0.1  # the check tells the two apart
    assert all(follows_the_controller(s) for s in after)
    # Every State while held said so, and the controller, told, froze its robust integrator: u_ψ
    # is constant through the hold (integrated through it, u_ψ wound up and joint 2 jerked to
    # 1.39 rad 160 ms after the re-arm, against 0.077 rad before). In the second after the re-arm
    # it tracks within twice its largest error before the stop on an idle machine (0.076 against
    # 0.10 rad); with both cores hogged, the late Torques held by contract took it to 0.22 once:
    # the bound is one that load has not passed and that wind-up cannot meet. No torque steps
    # beyond the rate limit.
    held = (trace.seq > tripped) & (trace.seq < rearmed)
    assert trace.safe[held].all() and not trace.safe[trace.seq >= rearmed].any()
    assert held.sum() > 0 and np.ptp(trace.u_psi[held], axis=0).max() == 0.0
    error = np.abs(trace.q_d - trace.q)
    second_after = (trace.seq > rearmed) & (trace.seq <= rearmed + round(1.0 / scenario.period))
    worst_after, worst_before = error[second_after].max(), error[trace.seq < stopped_at].max()
    assert worst_after <= 4 * worst_before, (worst_after, worst_before)
    steps = np.abs(np.diff(trace.tau_applied[trace.seq >= rearmed], axis=0))
    assert steps.max() <= scenario.gateway.torque_rate_limit * scenario.period + 1e-9, steps.max()
    # As root, the loop's two ends ran under SCHED_FIFO; the recorder, niced, at normal priority.
    if os.geteuid() == 0:
        assert policies == {"plant": os.SCHED_FIFO, "controller": os.SCHED_FIFO, "recorder": os.SCHED_OTHER}
    # The recorder's own loop yields to them; Zenoh's runtime in it does not, so its links' leases hold.
    assert niceness[recorder] == NICENESS and 0 in niceness.values(), niceness


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("setpriv"), reason="needs root and setpriv")
@pytest.mark.processes
@pytest.mark.realtime
def test_a_service_refused_a_realtime_priority_says_so_and_carries_on(tmp_path: Path) -> None:
    """Without CAP_SYS_NICE (dropped from the bounding set) SCHED_FIFO is refused: a notice, then
    the service's ordinary work (here: waiting for a plant that never comes)."""
    out = subprocess.run(["setpriv", "--bounding-set=-sys_nice", sys.executable, "-m", "ctm.services.serve", "controller",
                          "paper-2link", "--set", "clock.mode=realtime", "--run", "humble", "--peer-timeout", "1",
                          "--connect", f"tcp/127.0.0.1:{free_port()}", "--key-file", str(write_key_file(tmp_path, "humble"))],
                         capture_output=True, text=True, timeout=60)
    assert "controller: SCHED_FIFO refused (Operation not permitted)" in out.stderr
    assert out.returncode == 1 and "no plant for run humble within 1 s" in out.stderr


@pytest.mark.processes
def test_a_controller_that_does_not_batch_is_heard_per_tick_and_the_log_is_the_inprocess_runs(tmp_path: Path) -> None:
    """A lockstep controller of your own (docs/distributed.md) puts each Torque and Telemetry on its
    key and answers no `batched` query: the recorder subscribes to them, and the log holds every
    tick of the in-process run, beside the plant's batched State and Truth."""
    scenario = load_scenario("paper-2link", ["duration=1"])
    run = "own-controller"
    spec, endpoint, mcap = tmp_path / "scenario.json", f"tcp/127.0.0.1:{free_port()}", tmp_path / "run.mcap"
    spec.write_bytes(to_json(scenario))
    key_file = write_key_file(tmp_path, run)
    argv = commands(spec, run, mcap, endpoint, 30.0, key_file)
    services = Services({name: argv[name] for name in ("plant", "recorder")}, tmp_path)
    controller = ControllerSide(scenario)
    try:
        with open_node("controller", run, "lockstep", zenoh_config(connect=[endpoint], env={}),
                       read_key(key_file, run), scenario) as node:
            node.subscribe(node.keys["state"])
            torques, telemetry = node.publisher("torque"), node.publisher("telemetry")
            node.announce()
            node.wait_for(["plant"], 60.0)
            while services.procs["plant"].poll() is None:  # it leaves after the recorder has finalised
                if (item := node.next(0.2)) is not None and item[3]:
                    torque, told = controller.step(CODECS["state"].decode(item[1]))
                    torques.put(CODECS["torque"].encode(torque))
                    telemetry.put(CODECS["telemetry"].encode(told))
        codes = {name: proc.wait(timeout=60) for name, proc in services.procs.items()}
    finally:
        services.stop()
    assert codes == {"plant": 0, "recorder": 0}, {name: services.tail(name) for name in codes}
    log, reference = read_log(mcap), run_inproc(scenario)
    assert log.complete and {kind: log.counts[kind] for kind in TICK_KINDS} == dict.fromkeys(TICK_KINDS, scenario.steps)
    for field in FIELDS:
        np.testing.assert_allclose(getattr(log.trace, field), getattr(reference, field), rtol=0, atol=1e-9,
                                   err_msg=field)
