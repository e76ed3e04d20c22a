"""A stranger beside a placed run in peer mode: no fleet key, no certificate, on the same Zenoh
network as the agent and the operator. It hears the operator's requests (a queryable on
`ctm/agent/**`), asks the agent everything itself, and replays every request it heard. It learns
no run key, the agent does nothing it asks, and the run's figures are the in-process run's."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

import ctm
from ctm.apps.inproc import run_inproc
from ctm.apps.launch import free_port
from ctm.apps.placement import Fleet
from ctm.common.agents import AgentInfo, Fetch, Start, Stop, decode, encode
from ctm.common.fleet import FleetKeyError, new_fleet_key, open_run_key, seal_run_key
from ctm.common.keys import agent_key, agent_log_key, agent_status_key
from ctm.common.messages import SCHEMA_HASH
from ctm.common.metrics import evaluate
from ctm.common.result import as_dict
from ctm.common.scenario import load_scenario, to_json
from ctm.runtime.runkey import write_fleet_key
from ctm.runtime.transport import zenoh_config
from eavesdropper import Eavesdropper, heard_of
from test_agent import CTM, assert_metrics_equal, start, terminate

class Stranger(Eavesdropper):
    """A session that hears every request to the agents and replays each, from a thread of its own."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(endpoint)
        self.answers: list[bytes | str] = []  # to its replays: sealed payloads, or refusals
        self.queryable = self.session.declare_queryable("ctm/agent/**", lambda query: self.heard.put(heard_of(query)),
                                                        allowed_origin=zenoh.Locality.REMOTE)  # not its own requests
        self.start()

    def act(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        for reply in self.session.get(key, payload=payload, attachment=attachment, timeout=10):
            self.answers.append(reply.ok.payload.to_bytes() if reply.ok is not None
                                else reply.err.payload.to_bytes().decode())

    def ask(self, key: str, payload: bytes = b"") -> list[zenoh.Reply]:
        """The replies to one request of its own, asked again while none comes (a new session learns
        of the agent's queryables a moment after it connects)."""
        deadline = time.monotonic() + 30
        while not (replies := list(self.session.get(key, payload=payload, timeout=10))) and time.monotonic() < deadline:
            time.sleep(0.1)
        return replies

    def close(self) -> None:
        self.stop(30)
        self.queryable.undeclare()
        self.session.close()


def refused_unsealed(replies: list[zenoh.Reply]) -> bool:
    return len(replies) == 1 and replies[0].err is not None and \
        "refused the request: it does not prove the fleet credential" in replies[0].err.payload.to_bytes().decode()


@pytest.mark.processes
def test_a_stranger_beside_a_placed_run_learns_no_key_and_the_agent_obeys_it_in_nothing(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fleet_key = write_fleet_key(tmp_path / "fleet.key")
    monkeypatch.setenv("CTM_FLEET_KEY", str(tmp_path / "fleet.key"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    scenario = load_scenario("paper-2link", ["duration=1"])
    lab = start([*CTM, "agent", "--name", "lab", "--listen", endpoint, "--dir", str(tmp_path / "lab")],
                tmp_path / "lab.log")
    stranger = None
    try:
        with zenoh.open(zenoh_config(connect=[endpoint], env={})) as session:
            operator, deadline = Fleet(session, fleet_key), time.monotonic() + 120
            while not operator.replies(operator.send(agent_key("lab", "info"), b"", 2)):
                assert time.monotonic() < deadline and lab.poll() is None, (tmp_path / "lab.log").read_text()
            stranger = Stranger(endpoint)
            # Everything the stranger asks itself is refused unread: a start of its own (whose drive
            # would be imported in the agent), a stop, a forget, the status, the log, who the agent is.
            own = Start(run="mine", service="plant", version=ctm.__version__, schema=SCHEMA_HASH,
                        scenario=to_json(load_scenario("paper-2link", ["plant.drive=os:system"])),
                        sealed_key=seal_run_key(new_fleet_key(), bytes(32), "lab", "mine", "plant"))
            for key, payload in ((agent_key("lab", "start"), encode(own)), (agent_key("lab", "info"), b""),
                                 (agent_key("lab", "stop"), encode(Stop(run="mine", forget=True))),
                                 (agent_status_key("lab", "mine"), b""),
                                 (agent_log_key("lab", "mine"), encode(Fetch(offset=0)))):
                assert refused_unsealed(stranger.ask(key, payload)), key
            placed = subprocess.run([*CTM, "run", "--on", "plant=lab,controller=lab,recorder=lab", "--connect",
                                     endpoint, "--out", str(tmp_path / "runs"), "--json",
                                     *(arg for s in ("duration=1",) for arg in ("--set", s))],
                                    capture_output=True, text=True, timeout=300)
            assert placed.returncode == 0, placed.stderr + (tmp_path / "lab.log").read_text()
            time.sleep(1.0)  # the last replays
            stranger.close()
            (info, _), = operator.replies(operator.send(agent_key("lab", "info"), b"", 30))  # the agent lives on
            assert decode(AgentInfo, info).services == []
    finally:
        if stranger is not None and not stranger.stopping.is_set():
            stranger.close()
        terminate([lab])
    result = json.loads(placed.stdout)
    assert_metrics_equal(result, as_dict(evaluate(run_inproc(scenario))))
    # It heard the operator's every request, the run key among them, and could open none.
    starts = [decode(Start, payload) for key, payload, _ in stranger.captured if key.endswith("/start")]
    assert len(starts) == 3
    assert {s.service for s in starts} == {"plant", "controller", "recorder"}
    run_key = open_run_key(fleet_key, starts[0].sealed_key, "lab", starts[0].run, starts[0].service)
    assert all(run_key not in payload for _, payload, _ in stranger.captured)
    with pytest.raises(FleetKeyError):
        open_run_key(new_fleet_key(), starts[0].sealed_key, "lab", starts[0].run, starts[0].service)
    # Every replay was answered again as the original was, sealed to the operator: the stranger reads
    # nothing of it (no run key, no status, not the log), and none was carried out twice.
    answers = [a for a in stranger.answers if isinstance(a, bytes)]
    assert len(answers) > 10 and all(run_key not in a and b"MCAP" not in a and b"paper-2link" not in a
                                     for a in answers)
    log = (tmp_path / "lab.log").read_text()
    assert "refused a request on ctm/agent/lab/start: it does not prove the fleet credential (1 refused so far)" in log
    assert f"refused 5 requests without the fleet credential or out of its window; answered {len(stranger.captured)}" \
        " replayed ones again, carrying out none" in log, log
    assert log.count("agent: started the") == 3 and "mine" not in log  # the operator's three, nothing of its own
