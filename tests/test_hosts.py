"""A run spread over two hosts: network namespaces joined by a veth link, made by the test.

Host A runs the router and the plant (the drive side), host B the controller and the recorder,
all with the configs of deploy/. A second run throttles the link with `tc tbf`, as a degraded
field bus would be. Needs root and iproute2 (both on the CI machine); nothing leaves the host.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from ctm.common.scenario import load_scenario, to_json
from ctm.apps.hosts import Host, ip
from ctm.apps.inproc import run_inproc
from ctm.runtime.log import read_log
from test_services import write_key_file

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
pytestmark = [pytest.mark.root, pytest.mark.processes,
              pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                 reason="network namespaces need root and iproute2")]


@contextmanager
def two_hosts() -> Iterator[tuple[Host, Host]]:
    tag = secrets.token_hex(3)
    net = int(tag[:2], 16)  # a /30 of our own, per test, inside namespaces nobody else sees
    a = Host(f"ctm-{tag}-a", f"ctm{tag}a", f"10.213.{net}.1")
    b = Host(f"ctm-{tag}-b", f"ctm{tag}b", f"10.213.{net}.2")
    try:
        for host in (a, b):
            ip("netns", "add", host.netns)
            ip("-n", host.netns, "link", "set", "lo", "up")
        ip("link", "add", a.device, "netns", a.netns, "type", "veth", "peer", "name", b.device, "netns", b.netns)
        for host in (a, b):
            ip("-n", host.netns, "addr", "add", f"{host.address}/30", "dev", host.device)
            ip("-n", host.netns, "link", "set", host.device, "up")
        yield a, b
    finally:
        for host in (a, b):
            subprocess.run(["ip", "netns", "del", host.netns], capture_output=True)


def throttle(host: Host, rate: str) -> None:
    """A token-bucket limit on what `host` sends over the link. `tc` is looked for in the sbin folders
    too, which a PATH may leave out (Debian has `ip` in /usr/bin, `tc` only in /usr/sbin)."""
    tc = shutil.which("tc", path=f"{os.environ.get('PATH', '')}:/usr/sbin:/sbin")
    if tc is None:
        pytest.skip("needs tc (iproute2's traffic control) to throttle the link")
    done = subprocess.run(["ip", "netns", "exec", host.netns, tc, "qdisc", "add", "dev", host.device, "root", "tbf",
                           "rate", rate, "burst", "4kb", "latency", "100ms"], capture_output=True, text=True)
    assert done.returncode == 0, f"tc refused the token bucket: {done.stderr.strip()}"


def spread_run(tmp_path: Path, scenario, run: str, link_rate: str | None = None) -> tuple[dict[str, int], Path, str]:
    """Router + plant on host A, controller + recorder on host B; their exit codes, the log, their stderr."""
    spec = tmp_path / "scenario.json"
    spec.write_bytes(to_json(scenario))
    mcap = tmp_path / f"{run}.mcap"
    with two_hosts() as (a, b):
        if link_rate:
            throttle(a, link_rate)
            throttle(b, link_rate)
        router_at = f"tcp/{a.address}:7447"
        router = a.run(sys.executable, str(DEPLOY / "router.py"), "--listen", router_at, stdout=subprocess.DEVNULL)
        serve = [sys.executable, "-m", "ctm.services.serve"]
        common = [str(spec), "--run", run, "--connect", router_at, "--peer-timeout", "30",
                  "--key-file", str(write_key_file(tmp_path, run))]
        try:
            procs = {
                "plant": a.run(*serve, "plant", *common, "--config", str(DEPLOY / "plant.json5"),
                               stderr=subprocess.PIPE, text=True),
                "controller": b.run(*serve, "controller", *common, "--config", str(DEPLOY / "controller.json5"),
                                    stderr=subprocess.PIPE, text=True),
                "recorder": b.run(*serve, "recorder", *common, "--config", str(DEPLOY / "recorder.json5"),
                                  "--out", str(mcap), stderr=subprocess.PIPE, text=True),
            }
            codes = {name: proc.wait(timeout=120) for name, proc in procs.items()}
            plant_err = "\n".join(f"{n}: {p.stderr.read()}" for n, p in procs.items())
        finally:
            router.terminate()
            router.wait(timeout=10)
    return codes, mcap, plant_err


@pytest.mark.processes
def test_a_lockstep_run_across_two_hosts_equals_the_inprocess_run(tmp_path: Path) -> None:
    scenario = load_scenario("paper-panda6", ["duration=0.5"])
    codes, mcap, err = spread_run(tmp_path, scenario, "two-hosts")
    assert codes == {"plant": 0, "controller": 0, "recorder": 0}, err
    log, reference = read_log(mcap), run_inproc(scenario)
    assert log.complete and log.trace.ticks == scenario.steps
    np.testing.assert_allclose(log.trace.q, reference.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(log.trace.dq_hat, reference.dq_hat, rtol=0, atol=1e-9)


@pytest.mark.realtime
@pytest.mark.processes
def test_a_throttled_link_costs_deadlines_in_realtime_but_never_the_plants_clock(tmp_path: Path) -> None:
    """3 Mbit/s each way is about what a 1 kHz loop through a router needs (State, Truth, Torque
    and Telemetry cross the link, some twice): the queue delays every Torque past its deadline.
    The plant must keep its clock (realtime drops, never blocks), count the misses, trip the
    watchdog into the safe state, end the run and finalise the log. (Much below that, the
    sessions' keep-alives are lost too and the services part with "went away": also clean.)"""
    scenario = load_scenario("paper-2link", ["duration=2", "clock.mode=realtime"])
    codes, mcap, err = spread_run(tmp_path, scenario, "slow-link", link_rate="3mbit")
    assert codes == {"plant": 0, "controller": 0, "recorder": 0}, err
    log = read_log(mcap)
    end = next(e for e in log.events if e["kind"] == "end")
    assert end["counts"]["watchdog"] == 1 and end["counts"]["missed"] > scenario.gateway.watchdog_misses
    # A plant blocked by the link would start nearly every tick late; a busy 2-core machine makes
    # a few per cent late on its own (0–43 of 2000 measured idle), so only a minority may be.
    assert end["counts"]["overrun"] < 0.25 * scenario.steps
    assert log.complete and log.counts["state"] > 0
    # The link, not the controller, made them miss: Torques came, but after their tick (995 and
    # ~1400 of 2000 measured, depending on the machine's load), far more than the plant overran.
    assert end["counts"]["late"] > scenario.steps / 4 and end["counts"]["late"] > 2 * end["counts"]["overrun"]
