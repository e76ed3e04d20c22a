"""Hosts on one machine: network namespaces linked to a router host by veth pairs, with a Zenoh router
and a `ctm agent` on each, to try a deployment across hosts (`ctm run --on`) without a second machine.

Needs root and iproute2; nothing leaves the machine. The namespaces share the process table and the
file system, so every host's services and files are seen from outside them.
"""

from __future__ import annotations

import json
import secrets
import subprocess
import sys
import time
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping, Sequence

CTM = [sys.executable, "-m", "ctm.cli"]
PORT = 7447  # the router's, on every host's link to it


@dataclass(frozen=True)
class Host:
    """A network namespace, its device towards the router host and its address there."""

    netns: str
    device: str
    address: str

    def run(self, *argv: str, **options) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", self.netns, *argv], **options)


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@dataclass(frozen=True)
class Star:
    """The router host and the hosts linked to it: `router_at[name]` is the router's address as host `name` reaches it."""

    hub: Host
    hosts: dict[str, Host]
    router_at: dict[str, str]

    def prefix(self, name: str) -> list[str]:
        """What runs a command on host `name` ("hub": the router host)."""
        return ["ip", "netns", "exec", (self.hub if name == "hub" else self.hosts[name]).netns]

    def endpoint(self, name: str, protocol: str = "tcp") -> str:
        return f"{protocol}/{self.router_at[name]}:{PORT}"


@contextmanager
def star(names: Sequence[str]) -> Iterator[Star]:
    """A router host ("hub") and a host per name, each linked to the hub by a veth pair and a /30 of
    10.214.x.0/24 (x random, so that stars made at once do not meet); all removed on exit."""
    tag = secrets.token_hex(3)
    net = int(tag[:2], 16)
    hub = Host(f"ctm-{tag}-hub", "lo", "127.0.0.1")
    hosts = {name: Host(f"ctm-{tag}-{name}", f"ctm{tag}{i}", f"10.214.{net}.{4 * i + 2}") for i, name in enumerate(names)}
    router_at = {"hub": "127.0.0.1", **{name: f"10.214.{net}.{4 * i + 1}" for i, name in enumerate(names)}}
    try:
        for host in (hub, *hosts.values()):
            ip("netns", "add", host.netns)
            ip("-n", host.netns, "link", "set", "lo", "up")
        for i, (name, host) in enumerate(hosts.items()):
            ip("link", "add", f"ctm{tag}h{i}", "netns", hub.netns, "type", "veth", "peer", "name", host.device,
               "netns", host.netns)
            for netns, device, address in ((hub.netns, f"ctm{tag}h{i}", router_at[name]),
                                           (host.netns, host.device, host.address)):
                ip("-n", netns, "addr", "add", f"{address}/30", "dev", device)
                ip("-n", netns, "link", "set", device, "up")
        yield Star(hub, hosts, router_at)
    finally:
        for host in (hub, *hosts.values()):
            subprocess.run(["ip", "netns", "del", host.netns], capture_output=True)


def start(argv: Sequence[str], log: Path, prefix: Sequence[str] = (), cwd: Path | None = None) -> subprocess.Popen:
    """`argv` (on the host `prefix` names), its output appended to `log`."""
    with open(log, "ab") as out:
        return subprocess.Popen([*prefix, *argv], stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                cwd=cwd)


def terminate(procs: Sequence[subprocess.Popen]) -> None:
    """SIGTERM to those still running, SIGKILL to those not gone 30 s later."""
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    for proc in procs:
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def listed(endpoint: str, prefix: Sequence[str] = (), config: Path | None = None) -> list[dict]:
    """`ctm agents --json`, as the operator types it on the host `prefix` names."""
    out = subprocess.run([*prefix, *CTM, "agents", "--connect", endpoint, *(["--config", str(config)] if config else []),
                          "--json"], capture_output=True, text=True, timeout=120)
    if out.returncode != 0:
        raise RuntimeError(f"ctm agents exited {out.returncode}: {out.stderr.strip()}")
    return json.loads(out.stdout)


def wait_for_agents(endpoint: str, names: Sequence[str], prefix: Sequence[str] = (), config: Path | None = None,
                    timeout: float = 120) -> None:
    """Once every agent in `names` is listed (each imports the stack first: seconds on a busy machine)."""
    deadline = time.monotonic() + timeout
    while not set(names) <= {entry["name"] for entry in listed(endpoint, prefix, config)}:
        if time.monotonic() >= deadline:
            raise TimeoutError(f"agents {list(names)} not all up within {timeout:g} s")
        time.sleep(1)


def placed_run(endpoint: str, out: Path, on: str, *sets: str, prefix: Sequence[str] = (),
               config: Path | None = None) -> list[str]:
    """The command line of `ctm run --on ON` from the host `prefix` names (the scenario to append)."""
    return [*prefix, *CTM, "run", "--on", on, "--connect", endpoint, "--out", str(out), "--json",
            *(["--config", str(config)] if config else []), *(arg for s in sets for arg in ("--set", s))]


@contextmanager
def agents_on_hosts(root: Path, deploy: Path, leaves: Mapping[str, Sequence[str]]) -> Iterator[Star]:
    """A star of the hosts in `leaves` (name → the extra arguments of its agent), the router of
    `deploy` (the project's deploy/ folder: router.py, agent.json5) on the hub and an agent on every
    host, the hub's included, once all are listed; their logs and runs under `root`."""
    with star(list(leaves)) as net, ExitStack() as stack:
        router = start([*net.prefix("hub"), sys.executable, str(deploy / "router.py"), "--listen",
                        f"tcp/0.0.0.0:{PORT}"], root / "router.log")
        agents = [start([*net.prefix(name), *CTM, "agent", "--name", name, *extra, "--config",
                         str(deploy / "agent.json5"), "--connect", net.endpoint(name), "--dir", str(root / name)],
                        root / f"{name}.log") for name, extra in {"hub": [], **leaves}.items()]
        stack.callback(terminate, [router])
        stack.callback(terminate, agents)
        wait_for_agents(net.endpoint("hub"), ["hub", *leaves], net.prefix("hub"))
        yield net
