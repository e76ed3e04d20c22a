"""The recorder's loop, on real Zenoh sessions in one process and a real MCAP read back."""

from __future__ import annotations

import json
import time
from contextlib import ExitStack
from pathlib import Path

import pytest
from mcap.reader import make_reader

from ctm.common.keys import run_wildcard
from ctm.common.messages import CODECS
from ctm.common.scenario import load_scenario
from ctm.runtime.log import LogWriter
from ctm.runtime.transport import Stopped
from ctm.services.recorder.service import record
from test_transport import pair, state


def test_a_stopped_recorder_writes_what_had_already_arrived(tmp_path: Path) -> None:
    run, sent = "t-drain", 50
    with ExitStack() as stack:
        plant, recorder, _ = pair(stack, run, "recorder")
        recorder.subscribe(run_wildcard(run))
        recorder.announce()
        plant.wait_for(["recorder"], 5.0)
        states = plant.publisher("state")
        for seq in range(sent):
            states.put(CODECS["state"].encode(state(seq, [0.0, 0.0])))
        deadline = time.monotonic() + 5.0
        while recorder.inbox.qsize() < sent and time.monotonic() < deadline:
            time.sleep(0.01)
        recorder.stopping = True  # what the SIGTERM handler does: all of them are in, none written yet
        writer = LogWriter(tmp_path / "stopped.mcap", load_scenario("paper-2link"), run)
        with pytest.raises(Stopped):
            record(recorder, writer)
        writer.close()
    with open(tmp_path / "stopped.mcap", "rb") as f:
        seqs = [json.loads(m.data)["seq"] for _, _, m in make_reader(f).iter_messages(topics=["/state"])]
    assert seqs == list(range(sent))
