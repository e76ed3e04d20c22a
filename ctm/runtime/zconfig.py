"""Zenoh configs, built in one place (light to import: `ctm arm` starts with it).

A JSON5 file (`--config`, else the file named by `ZENOH_CONFIG`) or the embedded default, with
`--connect` / `--listen` endpoints laid over it. The embedded default is a peer on loopback with
multicast scouting off and an OS-chosen listening port, so a local run needs no router and two
runs on one machine never fight over a port: the launcher has the plant listen on an endpoint of
the run's own (ctm.apps.launch.local_endpoint), the others connect to it, and gossip through the
plant completes the mesh (in peer mode a peer does not forward for others, so every pair needs
its own link).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Mapping, Sequence

import zenoh

EMBEDDED: dict = {
    "mode": "peer",
    "scouting": {"multicast": {"enabled": False}},  # gossip stays on: it completes the mesh
    "transport": {"link": {"tx": {
        "lease": 1000,  # a hung peer's token goes within about a second
        # Express messages are a batch each; two per queue (the default) overflow whenever the
        # sending thread is descheduled for a millisecond, and realtime then drops. 16 batches
        # ride out a 16 ms stall; only a link that stays congested drops.
        "queue": {"size": {"real_time": 16, "data": 16}},
    }}},
    "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
    "connect": {
        "endpoints": [],
        # Services start together and the plant listens only after its imports: retry soon.
        "retry": {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 1.5},
    },
}


def zenoh_config(connect: Sequence[str] = (), listen: Sequence[str] = (), file: Path | None = None,
                 env: Mapping[str, str] = os.environ) -> zenoh.Config:
    # Zenoh's low-latency transport (no priority queues or batching) was tried for lockstep: +50 %
    # bare round trips, but with it a third of local runs' peers never found each other.
    source = file or env.get("ZENOH_CONFIG")
    config = zenoh.Config.from_file(str(source)) if source else zenoh.Config.from_json5(json.dumps(EMBEDDED))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return config


def unseen_hint(session: zenoh.Session, mode: str) -> str:
    """Why this session may see nothing of the others, from its links ("" if its links explain nothing):
    none at all, or a peer's links to routers only (through a router, peers do not reach each other;
    clients and peers reach its clients)."""
    info = session.info
    routers, peers = list(info.routers_zid()), list(info.peers_zid())
    if not routers and not peers:
        return ("no Zenoh link at all: does anything listen at the --connect endpoints, or connect to the --listen "
                "ones?")
    if routers and not peers and mode == "peer":
        return ("a Zenoh peer linked to a router only, and through a router peers do not reach each other: give "
                "it a client config (deploy/*.json5, mode client) or --listen where the others can connect")
    return ""
