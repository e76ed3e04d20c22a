"""Torques only from the run's controller: authenticators per message, and a forger in a realtime run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ctm.common.auth import TAG_BYTES, Freshness, Origin, RunKeyError, Sealer, new_key, parse_key, seal, verify
from ctm.common.messages import CODECS, Torque
from ctm.common.result import as_dict
from ctm.common.scenario import load_scenario, to_json
from ctm.apps.launch import Services, commands, free_port, run_distributed
from ctm.runtime.log import read_log
from ctm.runtime.runkey import read_key, write_key
from ctm.runtime.transport import open_node, zenoh_config
from loaded import LOADED, RATE_HZ
from test_services import plant_and_recorder, write_key_file

RUN = "forged"
TESTS = Path(__file__).resolve().parent


def test_a_seal_binds_the_payload_to_its_key_channel_sender_and_counter() -> None:
    key, payload = new_key(), b"\x82\xa3seq\x07"
    sealed = seal(key, "ctm/r1/torque", "controller", 7, payload)
    assert verify(key, "ctm/r1/torque", payload, sealed) == Origin("controller", 7)
    assert verify(key, "ctm/r1/torque", payload + b"!", sealed) is None
    assert verify(key, "ctm/r1/telemetry", payload, sealed) is None  # another channel
    assert verify(key, "ctm/r2/torque", payload, sealed) is None  # another run under the same key
    assert verify(new_key(), "ctm/r1/torque", payload, sealed) is None
    forged_counter = sealed[:TAG_BYTES] + (8).to_bytes(8, "big") + sealed[TAG_BYTES + 8:]
    assert verify(key, "ctm/r1/torque", payload, forged_counter) is None
    assert verify(key, "ctm/r1/torque", payload, sealed[:-1] + b"x") is None  # another sender
    assert all(verify(key, "ctm/r1/torque", payload, bad) is None for bad in (None, b"", sealed[:24]))
    sealer = Sealer(key, "ctm/r1/torque", "controller")
    assert [verify(key, "ctm/r1/torque", payload, sealer.seal(payload)).counter for _ in range(3)] == [0, 1, 2]


def test_only_newer_counters_are_fresh_per_channel_and_sender() -> None:
    fresh = Freshness()
    assert fresh.fresh("torque", Origin("controller", 0)) and fresh.fresh("torque", Origin("controller", 2))
    assert not fresh.fresh("torque", Origin("controller", 2)) and not fresh.fresh("torque", Origin("controller", 1))
    assert fresh.fresh("event", Origin("controller", 1)) and fresh.fresh("event", Origin("plant", 0))


def test_key_files_round_trip_bound_to_their_run_and_bad_ones_are_named(tmp_path: Path) -> None:
    key = write_key(tmp_path / "run.key", "r1")
    assert read_key(tmp_path / "run.key", "r1") == key and (tmp_path / "run.key").stat().st_mode & 0o077 == 0
    with pytest.raises(RunKeyError, match="run.key is the key of run r1, not of run r2: a key serves one run only"):
        read_key(tmp_path / "run.key", "r2")
    with pytest.raises(RunKeyError, match="f.key: not a ctm run key"):
        parse_key("zz", "f.key", "r1")
    with pytest.raises(RunKeyError, match="a ctm run key has 32 bytes, this one 2"):
        parse_key("abcd r1", "f.key", "r1")
    with pytest.raises(RunKeyError, match="f.key: a key file names the run it is for"):
        parse_key(key.hex(), "f.key", "r1")
    with pytest.raises(RunKeyError, match="No such file"):
        read_key(tmp_path / "missing.key", "r1")


def realtime_run(tmp_path: Path) -> tuple[dict, int]:
    """A 4 s realtime paper-2link (at a rate a loaded machine holds) with a forger process on its
    network; its metrics and how many Torques the forger sent."""
    scenario = load_scenario("paper-2link", ["duration=4", "clock.mode=realtime", *LOADED])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    attack = subprocess.Popen([sys.executable, str(TESTS / "forger.py"), endpoint, RUN], stdout=subprocess.PIPE,
                              text=True)
    try:
        result = as_dict(run_distributed(scenario, tmp_path, progress=False, run_id=RUN, endpoint=endpoint))
    finally:
        attack.terminate()
    return result, int(attack.communicate(timeout=30)[0])


@pytest.mark.processes
@pytest.mark.realtime
def test_a_forger_answering_every_state_is_counted_and_never_applied(tmp_path: Path) -> None:
    attacked, sent = realtime_run(tmp_path)
    steps = round(4 * RATE_HZ)
    assert sent > RATE_HZ, "the forger answered States for at least a second of the run"
    log = read_log(Path(attacked["mcap"]))
    assert log.complete and log.trace.ticks > 0.9 * steps  # the forged end Event ended nothing
    end = next(e for e in log.events if e["kind"] == "end" and e["source"] == "plant")
    assert end["detail"] != "forged" and end["seq"] == steps
    # The forgeries the plant saw are counted (a loaded machine's links drop many on the way: 1369
    # of 4000 arrived once); none was applied: every torque applied as sent is the controller's
    # Torque of the tick it names, and none is the forger's 50 N·m.
    assert 0 < end["counts"]["forged"] <= sent
    sent_by_controller = dict(zip(log.trace.seq.tolist(), log.trace.tau.tolist()))
    as_sent = [s for s in log.states if s.applied_as == "command" and s.applied_seq in sent_by_controller]
    assert as_sent and all(s.applied == sent_by_controller[s.applied_seq] for s in as_sent)
    assert np.all(np.abs(log.trace.tau_applied) < 50.0)
    recorder = " ".join(e["detail"] for e in log.events if e["source"] == "recorder" and e["kind"] == "forged")
    assert "torque" in recorder and "event" in recorder  # the log tells them from the run's own
    assert max(np.abs(log.trace.tau).max(axis=0)) < 50.0  # /torque holds the controller's only


@pytest.mark.processes
def test_a_controller_holding_another_key_is_named_and_nothing_runs(tmp_path: Path) -> None:
    """The controller's key file is another run key for the same run id: the plant says at the
    handshake whose token fails the run key and, at its peer timeout, that no controller proved it."""
    spec, endpoint = tmp_path / "scenario.json", f"tcp/127.0.0.1:{free_port()}"
    spec.write_bytes(to_json(load_scenario("paper-2link", ["duration=1"])))
    right, wrong = write_key_file(tmp_path / "right", RUN), write_key_file(tmp_path / "wrong", RUN)
    argv = commands(spec, RUN, tmp_path / "run.mcap", endpoint, 5.0, right)
    argv["controller"] = [str(wrong) if arg == str(right) else arg for arg in argv["controller"]]
    services = Services(argv, tmp_path)
    try:
        codes = {name: proc.wait(timeout=120) for name, proc in services.procs.items()}
    finally:
        services.stop()
    assert codes == {"plant": 1, "controller": 1, "recorder": 1}
    plant = services.stderr["plant"].read_text()
    assert "plant: ignored the controller token ctm/alive/controller/forged/" in plant
    assert (f"no controller and no recorder for run {RUN} within 5 s: a controller's token was ignored: its "
            "handshake reply fails its authenticator: does the controller hold this run's key?") in plant
    assert not (tmp_path / "run.mcap").exists()  # nothing ran: no tick was ever driven by that controller


@pytest.mark.processes
def test_a_controller_whose_torques_all_fail_their_seal_is_named_and_the_log_says_so(tmp_path: Path) -> None:
    """A controller that proves the run key at the handshake but seals its Torques with another (a
    controller written elsewhere, sealing wrongly): the plant aborts the run within a second naming
    the key, and `ctm evaluate` of the log gives that outcome."""
    scenario = load_scenario("paper-2link", ["duration=5"])
    services, endpoint, mcap, key_file = plant_and_recorder(tmp_path, scenario, RUN, 30.0)
    wrong = Sealer(new_key(), f"ctm/{RUN}/torque", "controller")
    try:
        with open_node("controller", RUN, "lockstep", zenoh_config(connect=[endpoint], env={}),
                       read_key(key_file, RUN), scenario) as node:
            node.subscribe(node.keys["state"])
            node.announce()
            node.wait_for(["plant"], 60.0)
            while services.procs["plant"].poll() is None:
                item = node.next(0.2)
                if item is not None and item[0] == "state":
                    state = CODECS["state"].decode(item[1])
                    torque = CODECS["torque"].encode(Torque(seq=state.seq, t=state.t, tau=[0.0, 0.0]))
                    node.session.put(node.keys["torque"], torque, attachment=wrong.seal(torque))
        codes = {name: proc.wait(timeout=60) for name, proc in services.procs.items()}
    finally:
        services.stop()
    reason = (f"the controller's Torques fail their authenticator: does it hold the key of run {RUN}? "
              "(1 Torque without a valid seal in 1 s, none with one)")
    assert codes["plant"] == 1 and reason in services.stderr["plant"].read_text()
    evaluated = subprocess.run([sys.executable, "-m", "ctm.cli", "evaluate", str(mcap), "--json"],
                               capture_output=True, text=True, timeout=60)
    result = json.loads(evaluated.stdout)
    assert evaluated.returncode == 3 and result["outcome"] == "aborted", evaluated.stderr
    assert result["reason"] == f"the plant aborted the run at tick 0: {reason}" and result["steps"] == 0
