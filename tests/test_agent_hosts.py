"""Placed runs across hosts: network namespaces, a router host linked to a drive host, a controller
host and the operator's host (a veth pair and a /30 each, made by the test), an agent on every one
of them, and `ctm run --on` typed on the operator's host. Needs root and iproute2; nothing leaves
the machine. The namespaces share the process table and the file system, so the test sees every
host's services, and the agents' --dir (the recorder's log is written on the router host and comes
back over Zenoh into an --out no agent was told of).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Iterator

import pytest

from loaded import LOADED, RATE_HZ
from ctm.runtime.log import read_log
from ctm.apps.hosts import CTM, PORT, Star, agents_on_hosts, listed, placed_run, star, start, terminate, wait_for_agents
from test_agent import DEPLOY, fleet_key, logs, none_left, serving, ticking  # noqa: F401
from test_hosts import pytestmark as needs_root
from test_secure import SECURE, deployment

pytestmark = [*needs_root, pytest.mark.usefixtures("fleet_key")]  # root and iproute2, or skip; the agents' fleet key
LEAVES = {"drive": ["--label", "drive=true"], "ctl": [], "desk": []}  # the hub (router host) has an agent too


@pytest.fixture(scope="module")
def hosts(tmp_path_factory, fleet_key: bytes) -> Iterator[tuple[Star, Path]]:
    root = tmp_path_factory.mktemp("hosts")
    with agents_on_hosts(root, DEPLOY, LEAVES) as net:
        yield net, root
    assert not serving(root)


@pytest.mark.processes
@pytest.mark.realtime
def test_a_placed_realtime_run_across_hosts_counts_its_misses_and_brings_its_log_back(hosts, tmp_path: Path) -> None:
    net, _ = hosts
    out = tmp_path / "runs"
    run = subprocess.run([*placed_run(net.endpoint("desk"), out, "plant=drive=true,controller=ctl,recorder=hub",
                                      *LOADED, prefix=net.prefix("desk")), "paper-panda6", "--mode", "realtime"],
                         capture_output=True, text=True, timeout=300)
    result = json.loads(run.stdout)
    # Both cores are shared by four hosts' agents, the router, the loop and the recorder (and in CI
    # by whatever else runs), so it runs at the rate of tests/loaded.py; even so the watchdog may
    # trip. What must hold is that the run goes to its end, says how it went (its exit code and
    # outcome agree with its log) and brings the whole log back. Its 1 kHz figures are
    # benchmarks/placed.py's.
    assert run.returncode == (0 if result["outcome"] == "ok" else 3) and result["outcome"] != "aborted", run.stderr
    assert result["placement"] == {"plant": "drive", "controller": "ctl", "recorder": "hub"}
    log = read_log(Path(result["mcap"]))
    end = next(e for e in log.events if e["kind"] == "end")
    assert Path(result["mcap"]).parent == out and log.complete and end["seq"] == 10 * RATE_HZ
    assert result["gateway"]["missed"] == end["counts"]["missed"]
    assert (result["outcome"] == "safe-state") == (end["counts"].get("watchdog", 0) > 0)


@pytest.mark.processes
def test_sigterm_to_a_placed_run_leaves_no_service_on_any_host_and_its_log_finalised_here(hosts,
                                                                                         tmp_path: Path) -> None:
    net, root = hosts
    out = tmp_path / "runs"
    old = logs(root, "hub")
    run = start(placed_run(net.endpoint("desk"), out, "plant=drive,controller=ctl,recorder=hub", "duration=60",
                           prefix=net.prefix("desk")), tmp_path / "run.log")  # `ip netns exec` execs ctm: its pid
    try:
        ticking(root, "hub", old, run)
        run.send_signal(signal.SIGTERM)
        signalled = time.monotonic()
        assert none_left(root, 5) == []
        print(f"SIGTERM to a placed run: no service left on any host {time.monotonic() - signalled:.2f} s later")
        assert run.wait(timeout=60) == 128 + signal.SIGTERM, (tmp_path / "run.log").read_text()
    finally:
        terminate([run])
    (mcap,) = out.glob("*.mcap")
    log = read_log(mcap)
    assert log.complete and 0 < log.trace.ticks < 60_000


def ask_to_start(net: Star, root: Path, who: str, timeout: float) -> subprocess.CompletedProcess:
    """From the operator's host, with `who`'s certificate: a Start the agent on the drive host would
    carry out (a valid request, its requester's token declared), and what came back within `timeout` s."""
    script = f"""
import os, zenoh, ctm
from ctm.apps.placement import Fleet
from ctm.common.agents import Start, encode
from ctm.common.fleet import seal_run_key
from ctm.runtime.runkey import read_fleet_key
from ctm.common.keys import agent_key, launcher_token
from ctm.common.messages import SCHEMA_HASH
from ctm.common.scenario import load_scenario, to_json
from ctm.runtime.transport import zenoh_config
with zenoh.open(zenoh_config([{net.endpoint('desk', 'tls')!r}], (), {str(root / f'{who}.json5')!r})) as session:
    token = session.liveliness().declare_token(launcher_token("not-yours"))
    fleet_key = read_fleet_key(os.environ["CTM_FLEET_KEY"])
    fleet = Fleet(session, fleet_key)
    request = Start(run="not-yours", service="plant", scenario=to_json(load_scenario("paper-2link")),
                    sealed_key=seal_run_key(fleet_key, bytes(32), "drive", "not-yours", "plant"),
                    version=ctm.__version__, schema=SCHEMA_HASH)
    for payload, refusal in fleet.replies(fleet.send(agent_key("drive", "start"), encode(request), {timeout})):
        print("ok" if payload is not None else "refused: " + refusal)
"""
    return subprocess.run([*net.prefix("desk"), sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.processes
def test_in_the_secured_deployment_a_strangers_launch_request_is_refused(tmp_path: Path) -> None:
    with star(["drive", "desk"]) as net, ExitStack() as stack:
        root = deployment(tmp_path, "tls/ROUTER_HOST:7447")  # each host's --connect names its own way there
        subprocess.run([sys.executable, str(SECURE / "certs.py"), str(root / "certs"), "--service", "agent",
                        *(arg for address in net.router_at.values() for arg in ("--router-host", address))],
                       check=True, stdout=subprocess.DEVNULL)
        router = start([*net.prefix("hub"), sys.executable, str(SECURE.parent / "router.py"), str(root / "router.json5"),
                        "--listen", f"tls/0.0.0.0:{PORT}"], root / "router.log")
        drive = start([*net.prefix("drive"), *CTM, "agent", "--name", "drive", "--config", str(root / "agent.json5"),
                       "--service-configs", str(root), "--connect", net.endpoint("drive", "tls"),
                       "--dir", str(root / "drive")], root / "drive.log")
        stack.callback(terminate, [router, drive])
        operator = root / "operator.json5"
        wait_for_agents(net.endpoint("desk", "tls"), ["drive"], net.prefix("desk"), operator)
        # A stranger (signed by the CA, named by no policy) and a service's certificate get no answer
        # at all: the router drops their requests, and they do not even see the agent.
        for who in ("intruder", "recorder"):
            asked = ask_to_start(net, root, who, 3)
            assert asked.returncode == 0 and asked.stdout == "", asked.stderr
            assert listed(net.endpoint("desk", "tls"), net.prefix("desk"), root / f"{who}.json5") == []
        # The operator's same request is carried out, and its plant stopped once the operator's
        # session, with its token, has gone.
        asked = ask_to_start(net, root, "operator", 60)  # the agent checks the scenario first
        assert asked.stdout == "ok\n", asked.stderr
        assert "started the plant of run not-yours" in (root / "drive.log").read_text()
        assert none_left(root, 30) == []
