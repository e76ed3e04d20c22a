"""The recorder's loop, on real Zenoh sessions in one process and a real MCAP read back."""

from __future__ import annotations

import json
import queue
import time
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from ctm.common.keys import run_wildcard
from ctm.common.messages import BATCH_CODEC, CODECS, TICK_KINDS, Batch, Sealed, Telemetry, Torque, Truth
from ctm.common.scenario import load_scenario
from ctm.runtime.log import LogWriter
from ctm.runtime.transport import Batcher, Stopped, open_node, zenoh_config
from ctm.services.recorder.service import record
from loaded import wait_linked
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


def test_batched_ticks_are_logged_whole_in_order_and_a_forged_or_replayed_message_inside_a_batch_is_not(
        tmp_path: Path) -> None:
    """Lockstep: the plant's Truth and the controller's Telemetry come in Batches of different
    sizes, ticks behind their States; the log holds every message once, each tick whole and State
    first. A stranger re-sends a Truth taken out of a Batch on its own key (a replay); a holder of
    the key sends a Batch with a Telemetry whose seal fails (a forgery), that Truth again (a
    replay) and one Batch that does not decode: counted, said, and not logged as the run's."""
    run, ticks = "t-batch", 120
    with ExitStack() as stack:
        plant, recorder, endpoint = pair(stack, run, "recorder")
        joined = [stack.enter_context(open_node(name, run, "lockstep", zenoh_config(connect=[endpoint], env={}),
                                                plant.key)) for name in ("controller", "injector")]
        controller, injector = joined
        stranger = stack.enter_context(zenoh.open(zenoh_config(connect=[endpoint], env={})))
        captured: queue.SimpleQueue = queue.SimpleQueue()
        stranger.declare_subscriber(f"ctm/{run}/batch", lambda sample: captured.put(sample.payload.to_bytes()))
        recorder.subscribe(run_wildcard(run))
        recorder.announce()
        for node in (plant, *joined):
            node.announce()
            node.wait_for(["recorder"], 10.0)
        wait_linked(recorder.session, [injector.session, stranger])  # what they send must reach it
        states, torques = plant.publisher("state"), controller.publisher("torque")
        truths, telemetries = Batcher(plant, ticks=50), Batcher(controller, ticks=30)
        truth, telemetry = truths.publisher("truth"), telemetries.publisher("telemetry")
        plant.event(0.0, "start", f"{ticks} ticks, lockstep", 0, wall_ns=time.time_ns(), channels=list(TICK_KINDS))
        for seq in range(ticks):
            t, q = seq * 1e-3, [0.1 * seq, 0.0]
            states.put(CODECS["state"].encode(state(seq, q)))
            torques.put(CODECS["torque"].encode(Torque(seq=seq, t=t, tau=q)))
            telemetry.put(CODECS["telemetry"].encode(Telemetry(seq=seq, t=t, q_d=q, dq_d=q, q_hat=q, dq_hat=q, u=q,
                                                               u_psi=q, tau=q)))
            telemetries.tick()
            truth.put(CODECS["truth"].encode(Truth(seq=seq, t=t, q=q, dq=q, tau_d=q, tau_applied=q)))
            truths.tick()
            if seq == 60:  # the plant's first Batch has gone: take its first Truth out of it
                taken = BATCH_CODEC.decode(captured.get(timeout=10.0)).messages[0]
                while taken.kind != "truth":  # the controller's first Batch leads with its Telemetry
                    taken = BATCH_CODEC.decode(captured.get(timeout=10.0)).messages[0]
                stranger.put(f"ctm/{run}/truth", taken.payload, attachment=taken.seal)
                batches = injector.publisher("batch")
                batches.put(b"\xc1 not a batch")
                forged = Sealed(kind="telemetry", payload=telemetries._messages[-1].payload, seal=b"\x00" * 40)
                injected = BATCH_CODEC.encode(Batch(messages=[forged, taken]))
                batches.put(injected)
        # The injector is another session: its Batch may come after the run's last tick, when the
        # recorder would have finished. Once the stranger beside the recorder has it, so has the recorder.
        arrived = captured.get(timeout=10.0)
        while arrived != injected:
            arrived = captured.get(timeout=10.0)
        truths.flush(), telemetries.flush()
        plant.event(ticks * 1e-3, "end", f"{ticks} ticks", ticks)
        writer = LogWriter(tmp_path / "batched.mcap", load_scenario("paper-2link"), run, flush_every=100)
        closing = record(recorder, writer)
        writer.close()
    assert closing.kind == "end"
    with open(tmp_path / "batched.mcap", "rb") as f:
        written = [(channel.topic[1:], json.loads(message.data)) for _, channel, message
                   in make_reader(f).iter_messages(log_time_order=False)]
    ticked = [(kind, message["seq"]) for kind, message in written if kind in TICK_KINDS]
    for kind in TICK_KINDS:
        assert [seq for k, seq in ticked if k == kind] == list(range(ticks)), kind
    assert [seq for _, seq in ticked] == sorted(seq for _, seq in ticked), "ticks in order"
    assert [k for k, _ in ticked[::4]] == ["state"] * ticks, "each tick whole, State first"
    said = {(m["kind"], m["detail"]) for kind, m in written if kind == "event" and m["source"] == "recorder"}
    assert ("forged", "not logged, without the run's authenticator: 1 telemetry") in said
    assert ("replayed", "not logged, already received (replays): 2 truth") in said
    assert ("rejected", "a Batch that cannot be decoded") in said
