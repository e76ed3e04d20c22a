"""The live view: a Foxglove client connected to `ctm run --live` sees the log's channels and data."""

import pytest
import json
import threading
import time
from pathlib import Path

from websockets.sync.client import connect

from ctm.common.scenario import load_scenario
from ctm.apps.launch import free_port, run_distributed
from ctm.runtime.log import channel_schemas

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk serves (the Foxglove app speaks it)
MESSAGE_DATA = 0x01  # first byte of a binary server frame carrying a message


def connect_when_up(uri: str, timeout: float = 30.0):
    deadline = time.monotonic() + timeout
    while True:
        try:
            return connect(uri, subprotocols=[SUBPROTOCOL], open_timeout=2)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


@pytest.mark.processes
def test_a_foxglove_client_receives_the_runs_states_and_arm_live(tmp_path: Path) -> None:
    port = free_port()
    scenario = load_scenario("paper-2link", ["duration=4"])
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(run=run_distributed(scenario, tmp_path, False, live=port)))
    runner.start()
    try:
        with connect_when_up(f"ws://127.0.0.1:{port}") as ws:
            channels: dict[str, dict] = {}
            expected = channel_schemas()  # the log's: ctm's five and the viewers' (/tf/…, /arm/…, /log)
            while not set(expected) <= set(channels):  # one advertise frame or several, as the server pleases
                frame = ws.recv(timeout=30)
                if isinstance(frame, str) and json.loads(frame).get("op") == "advertise":
                    channels.update({c["topic"]: c for c in json.loads(frame)["channels"]})
            assert {t: (c["schemaName"], c["schema"].encode(), c["encoding"]) for t, c in channels.items()} == {
                t: (name, data, "json") for t, (name, data) in expected.items()}
            topics = {1: "/state", 2: "/tf/actual"}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": sub, "channelId": channels[name]["id"]} for sub, name in topics.items()]}))
            first: dict[str, dict] = {}
            while len(first) < len(topics):
                frame = ws.recv(timeout=30)
                if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                    # opcode, subscription id (u32), log time (u64), then the JSON message itself
                    first.setdefault(topics[int.from_bytes(frame[1:5], "little")], json.loads(frame[1 + 4 + 8:]))
            assert len(first["/state"]["q"]) == 2 and first["/state"]["seq"] >= 0
            assert [t["child_frame_id"] for t in first["/tf/actual"]["transforms"]] == ["actual/joint1", "actual/joint2"]
    finally:
        runner.join(timeout=60)
    assert result["run"].steps == scenario.steps  # the live view costs the log nothing
