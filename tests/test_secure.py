"""The secured deployment of deploy/secure, end to end on loopback: a router with mutual TLS and an
access-control list, the three services as its clients, and sessions that try what they may not.

Certificates come from deploy/secure/certs.py; the shipped configs are used as they are, with only
their relative `certs/` paths pointed at this test's directory and ROUTER_HOST at loopback.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import zenoh

from ctm.common.messages import CODECS, Event, Torque
from loaded import LOADED, RATE_HZ
from ctm.common.scenario import load_scenario, to_json
from ctm.apps.launch import Services, free_port
from ctm.runtime.log import read_log
from test_services import write_key_file
from ctm.runtime.transport import zenoh_config

SECURE = Path(__file__).resolve().parent.parent / "deploy" / "secure"
RUN = "guarded"
FORGED = {"controller": 1_000_000, "recorder": 2_000_000, "intruder": 3_000_000}  # whose key signs: first seq


def deployment(root: Path, endpoint: str) -> Path:
    """Certificates for the router, the services, an operator and an intruder (a CA-signed name no
    policy knows), and the shipped configs with their `certs/` paths pointed here."""
    certs = root / "certs"
    subprocess.run([sys.executable, str(SECURE / "certs.py"), str(certs), "--router-host", "127.0.0.1"],
                   check=True, stdout=subprocess.DEVNULL)
    subprocess.run([sys.executable, str(SECURE / "certs.py"), str(certs), "--service", "operator",
                    "--service", "intruder"], check=True, stdout=subprocess.DEVNULL)
    for config in SECURE.glob("*.json5"):
        text = config.read_text().replace('"certs/', f'"{certs}/').replace("tls/ROUTER_HOST:7447", endpoint)
        (root / config.name).write_text(text)
    (root / "intruder.json5").write_text((root / "recorder.json5").read_text().replace("recorder", "intruder"))
    return root


def session_of(root: Path, who: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(file=root / f"{who}.json5"))


def without_certificate(root: Path) -> zenoh.Config:
    """A plain TLS client: it trusts the router, but has nothing to show it."""
    config = zenoh_config(file=root / "operator.json5")
    config.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(root / "certs" / "ca.pem")}))
    return config


def signed_by_another_ca(root: Path) -> zenoh.Config:
    """A controller certificate, with the right name, from a CA the router does not trust."""
    rogue = root / "rogue"
    subprocess.run([sys.executable, str(SECURE / "certs.py"), str(rogue), "--service", "controller"], check=True,
                   stdout=subprocess.DEVNULL)
    config = zenoh_config(file=root / "controller.json5")
    config.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(rogue / "controller.pem")))
    config.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(rogue / "controller-key.pem")))
    return config


def refused(config: zenoh.Config) -> bool:
    """Whether the router turns this client away (tried for one second, not the configs' 30)."""
    config.insert_json5("connect/timeout_ms", "1000")
    try:
        zenoh.open(config).close()
    except zenoh.ZError:
        return True
    return False


def arm_as(root: Path, who: str, timeout: float) -> subprocess.Popen:
    """`ctm arm` with `who`'s certificate and the run's key, started now: the run lasts seconds, and two CLI starts,
    TLS handshakes and waits in a row could outlast it on a loaded machine."""
    return subprocess.Popen([sys.executable, "-m", "ctm.cli", "arm", RUN, "--config", str(root / f"{who}.json5"),
                             "--timeout", f"{timeout:g}", "--key-file", str(root / "run.key")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def forge_torques(session: zenoh.Session, first_seq: int) -> None:
    for seq in range(first_seq, first_seq + 3):
        session.put(f"ctm/{RUN}/torque", CODECS["torque"].encode(Torque(seq=seq, t=seq * 1e-3, tau=[0.0, 0.0])))


def states_heard(session: zenoh.Session, seconds: float) -> int:
    heard = []
    with session.declare_subscriber(f"ctm/{RUN}/state", lambda sample: heard.append(sample)):
        time.sleep(seconds)
    return len(heard)


def service_commands(root: Path, spec: Path, mcap: Path) -> dict[str, list[str]]:
    """`ctm serve` arguments of the three services, each with its certificate's config."""
    return {name: [name, str(spec), "--run", RUN, "--config", str(root / f"{name}.json5"),
                   "--peer-timeout", "30", "--key-file", str(write_key_file(root, RUN)), *extra]
            for name, extra in (("plant", ["--progress"]), ("controller", []), ("recorder", ["--out", str(mcap)]))}


@pytest.fixture
def secured_run(tmp_path: Path):
    """A realtime run of the three services through the secured router, yielded once it ticks."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    root = deployment(tmp_path, endpoint)
    router = subprocess.Popen([sys.executable, str(SECURE.parent / "router.py"), str(root / "router.json5"),
                               "--listen", endpoint], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    # At a rate and with a watchdog a loaded machine holds (tests/loaded.py): this test's own sessions
    # load it too, and a tripped watchdog would have the operator's `ctm arm` re-arm it, not be refused.
    scenario = load_scenario("paper-2link", ["duration=15", "clock.mode=realtime", *LOADED])
    mcap = tmp_path / f"{RUN}.mcap"
    spec = tmp_path / "scenario.json"
    spec.write_bytes(to_json(scenario))
    with tempfile.TemporaryDirectory() as scratch:
        services = Services(service_commands(root, spec, mcap), Path(scratch))
        try:
            deadline = time.monotonic() + 60
            while services.tick < 200 and time.monotonic() < deadline and not services.failed():
                time.sleep(0.01)
            assert services.tick >= 200, {name: services.tail(name) for name in services.procs}
            yield root, services, mcap, scenario
        finally:
            services.stop()
            router.terminate()
            router.wait(timeout=10)


@pytest.mark.processes
@pytest.mark.realtime
def test_only_the_holders_of_the_right_certificates_can_connect_drive_listen_or_rearm(secured_run) -> None:
    root, services, mcap, scenario = secured_run
    # The operator's answer must come while the run lasts (not within 2 s, once, with both cores
    # hogged and a second suite running); the recorder's never comes: it waits its timeout out.
    operator, recorder_arms = arm_as(root, "operator", 20), arm_as(root, "recorder", 2)
    with session_of(root, "controller") as stolen_key, session_of(root, "recorder") as listener, \
            session_of(root, "intruder") as intruder:
        for who, session in (("controller", stolen_key), ("recorder", listener), ("intruder", intruder)):
            forge_torques(session, FORGED[who])
        note = Event(t=0.0, source="recorder", kind="note", detail="the recorder's certificate may put events")
        listener.put(f"ctm/{RUN}/event", CODECS["event"].encode(note))
        heard = {"recorder": states_heard(listener, 0.3), "intruder": states_heard(intruder, 0.3)}
    operator_err, recorder_err = (arm.communicate(timeout=60)[1] for arm in (operator, recorder_arms))
    for name in ("plant", "controller", "recorder"):
        assert services.procs[name].wait(timeout=60) == 0, services.tail(name)
    # The router outlives the run: who may connect at all is asked of it alone.
    assert not refused(zenoh_config(file=root / "operator.json5"))  # the control for the two below
    assert refused(without_certificate(root)) and refused(signed_by_another_ca(root))

    log = read_log(mcap)
    # Connected to the end (the plant's end Event, never dropped, is in). Realtime data is dropped
    # rather than stall the loop: with both cores hogged, the niced recorder behind TLS and the
    # router kept 9131 and 9371 of 15000 States, idle nearly all.
    assert log.complete and log.counts["state"] > 0.25 * scenario.steps
    assert any(e["kind"] == "end" and e["source"] == "plant" for e in log.events)
    # A stolen controller certificate gets its three Torques through the router to the plant, where,
    # without the run's key, they are counted as forged and never applied: the router's ACL let
    # them by, so the absence of the other two sessions' is the ACL's doing.
    end = next(e for e in log.events if e["kind"] == "end" and e["source"] == "plant")
    assert end["counts"]["forged"] == 3 and not any(e["kind"] == "rejected" for e in log.events)
    # The recorder's certificate may put events: the session was connected all along, and the
    # recorder, not given the run's key with it, logged its note as forged rather than as the run's.
    forged = [e["detail"] for e in log.events if e["kind"] == "forged" and e["source"] == "recorder"]
    assert any("on event" in detail for detail in forged) and not any(e["kind"] == "note" for e in log.events)
    assert heard["recorder"] > 0.3 * RATE_HZ / 3 and heard["intruder"] == 0  # a third of the 0.3 s's States
    assert operator.returncode == 1 and "not in the safe state" in operator_err  # it reached the plant
    assert recorder_arms.returncode == 1 and "no plant of this run answered" in recorder_err




@pytest.mark.processes
def test_a_lockstep_run_through_the_secured_router_logs_every_tick_from_the_batches(tmp_path: Path) -> None:
    """The access-control list lets the plant and the controller put their Batches and answer what
    they batch: the recorder, hearing no State or Torque a tick, still logs every tick once."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    root = deployment(tmp_path, endpoint)
    router = subprocess.Popen([sys.executable, str(SECURE.parent / "router.py"), str(root / "router.json5"),
                               "--listen", endpoint], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    scenario = load_scenario("paper-2link", ["duration=1"])
    mcap, spec = tmp_path / f"{RUN}.mcap", tmp_path / "scenario.json"
    spec.write_bytes(to_json(scenario))
    with tempfile.TemporaryDirectory() as scratch:
        services = Services(service_commands(root, spec, mcap), Path(scratch))
        try:
            codes = {name: proc.wait(timeout=120) for name, proc in services.procs.items()}
            assert set(codes.values()) == {0}, {name: services.tail(name) for name in codes}
        finally:
            services.stop()
            router.terminate()
            router.wait(timeout=10)
    log = read_log(mcap)
    assert log.complete and log.counts == {**dict.fromkeys(("state", "torque", "telemetry", "truth"), scenario.steps),
                                           "event": 2}, log.counts  # no replay said: each message came once
