"""A placed run in the secured deployment of deploy/secure, on loopback: the router with mutual TLS
and its access-control list, an agent with the ctm-agent certificate whose services each get their
own (--service-configs), the operator's `ctm run --on`, and requests from certificates that may not ask.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

import ctm
from ctm.common.agents import AgentInfo, Start, decode, encode
from ctm.common.fleet import seal_run_key
from ctm.common.keys import agent_key, launcher_token
from ctm.common.messages import SCHEMA_HASH
from ctm.common.metrics import evaluate
from ctm.common.result import as_dict
from ctm.common.scenario import load_scenario, to_json
from ctm.apps.inproc import run_inproc
from ctm.apps.launch import free_port
from ctm.apps.placement import Fleet
from ctm.runtime.transport import zenoh_config
from test_agent import (CTM, assert_metrics_equal, fleet_key, none_left, placed_run, serving, start,  # noqa: F401
                        terminate, wait_for_agents)
from test_secure import SECURE, deployment, session_of

pytestmark = pytest.mark.processes


@pytest.mark.processes
def test_only_the_operators_certificate_may_ask_an_agent_to_start_anything(tmp_path: Path, fleet_key: bytes) -> None:
    endpoint = f"tls/127.0.0.1:{free_port()}"
    root = deployment(tmp_path, endpoint)
    subprocess.run([sys.executable, str(SECURE / "certs.py"), str(root / "certs"), "--service", "agent"], check=True,
                   stdout=subprocess.DEVNULL)
    router = start([sys.executable, str(SECURE.parent / "router.py"), str(root / "router.json5"), "--listen", endpoint],
                   root / "router.log")
    lab = start([*CTM, "agent", "--name", "lab", "--config", str(root / "agent.json5"), "--service-configs", str(root),
                 "--dir", str(root / "lab")], root / "lab.log")
    operator = root / "operator.json5"
    try:
        wait_for_agents(endpoint, ["lab"], config=operator)
        scenario = load_scenario("paper-2link", ["duration=0.5"])
        request = Start(run="not-yours", service="plant", scenario=to_json(scenario), version=ctm.__version__,
                        sealed_key=seal_run_key(fleet_key, bytes(32), "lab", "not-yours", "plant"), schema=SCHEMA_HASH)
        # A request the agent would carry out but for the fleet credential: a valid Start, and the requester's token is there
        # (the recorder's certificate may declare tokens). From a service's certificate and from a
        # stranger's (signed by the CA, named by no policy), the router drops it: no answer, nothing
        # started, and not even who the agent is.
        with session_of(root, "recorder") as recorder, session_of(root, "intruder") as stranger:
            token = recorder.liveliness().declare_token(launcher_token("not-yours"))
            for session in (recorder, stranger):
                assert list(session.get(agent_key("lab", "start"), payload=encode(request), timeout=3)) == []
                assert list(session.get(agent_key("lab", "info"), timeout=3)) == []
            token.undeclare()
        with zenoh.open(zenoh_config(file=operator)) as session:
            fleet = Fleet(session, fleet_key)
            ((info, _),) = fleet.replies(fleet.send(agent_key("lab", "info"), b"", 30))
            assert decode(AgentInfo, info).services == []
        assert "not-yours" not in (root / "lab.log").read_text()
        # The operator's run goes through, its services each with their own certificate.
        out = subprocess.run(placed_run(endpoint, tmp_path / "runs", "plant=lab,controller=lab,recorder=lab",
                                        "duration=0.5", config=operator), capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr + (root / "lab.log").read_text()
        assert_metrics_equal(json.loads(out.stdout), as_dict(evaluate(run_inproc(scenario))))
    finally:
        terminate([lab, router])
    assert none_left(root, 10) == [] and serving(root) == []
