"""Strangers beside a lockstep run. Messages are bound to their run, channel and place in their
sender's stream: a replayer re-sends everything it captures (States, Torques, Telemetry, Truth,
Events; Telemetry on the torque key too; each message of a lockstep Batch on its own key too), and
a previous run's capture is re-sent into the next run
under the same key bytes; tokens count only once proven: a stranger's, before and during the run,
count for nothing. No figure of any run moves; the logs count what was dropped or ignored."""

from __future__ import annotations

import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import zenoh

from ctm.apps.inproc import run_inproc
from ctm.apps.launch import free_port, run_distributed
from ctm.common.keys import token_key
from ctm.common.messages import BATCH_CODEC
from ctm.common.metrics import evaluate
from ctm.common.result import as_dict
from ctm.common.scenario import load_scenario
from ctm.runtime.log import read_log
from ctm.runtime.runkey import write_key
from ctm.runtime.transport import zenoh_config
from eavesdropper import Eavesdropper, Heard, heard_of
from test_services import FIELDS

Captured = Heard


class Replayer(Eavesdropper):
    """A session on the run's network that re-sends, from a thread of its own, every message of
    `run` it hears (each message of a Batch on its own key too, and each Telemetry once more on the
    torque key), and anything given to `send`."""

    def __init__(self, endpoint: str, run: str) -> None:
        super().__init__(endpoint)
        self.sent = 0
        self.subscriber = self.session.declare_subscriber(f"ctm/{run}/**", lambda sample: self.heard.put(
            heard_of(sample)), allowed_origin=zenoh.Locality.REMOTE)  # not its own replays again
        self.start()

    def act(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        run_key, kind = key.rsplit("/", 1)
        heard = [(kind, payload, attachment)]
        if kind == "batch":  # and each message of a Batch on the key it was sealed for
            heard += [(m.kind, m.payload, m.seal) for m in BATCH_CODEC.decode(payload).messages]
        for kind, payload, attachment in heard:
            self.send(f"{run_key}/{kind}", payload, attachment)
            if kind == "telemetry":
                self.send(f"{run_key}/torque", payload, attachment)

    def send(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        self.session.put(key, payload, attachment=attachment)
        self.sent += 1

    def close(self) -> list[Captured]:
        self.stop(10)
        self.subscriber.undeclare()
        self.session.close()
        return self.captured


def attacked_run(tmp_path: Path, scenario, run: str, key: bytes, old: list[Captured] = (),
                 old_run: str = "") -> tuple[dict, list[Captured], int]:
    """A lockstep run with a replayer beside it from the start, which also re-sends `old` (another
    run's capture) moved onto this run's keys; the result, what it captured and how many it sent."""
    endpoint, key_file = f"tcp/127.0.0.1:{free_port()}", tmp_path / f"{run}.key"
    write_key(key_file, run, key)
    with ThreadPoolExecutor(1) as pool:
        future = pool.submit(run_distributed, scenario, tmp_path, progress=False, run_id=run, endpoint=endpoint,
                             key_file=key_file)
        replayer = Replayer(endpoint, run)
        try:
            for key_expr, payload, attachment in old:
                if future.done():
                    break
                replayer.send(key_expr.replace(f"ctm/{old_run}/", f"ctm/{run}/", 1), payload, attachment)
            result = as_dict(future.result(timeout=300))
        finally:
            captured = replayer.close()
    return result, captured, replayer.sent


def assert_figures_of_inproc(result: dict, scenario) -> None:
    """The log holds the in-process run's every tick, to the last digit, one message of each per tick."""
    log = read_log(Path(result["mcap"]))
    reference = run_inproc(scenario)
    assert log.complete and log.trace.ticks == scenario.steps
    for kind in ("state", "torque", "telemetry", "truth"):
        assert log.counts[kind] == scenario.steps, kind
    for field in FIELDS:
        np.testing.assert_array_equal(getattr(log.trace, field), getattr(reference, field), err_msg=field)
    expected = as_dict(evaluate(reference))
    for metric in ("rms_tracking_error", "steady_state_error", "max_tracking_error", "rms_velocity_estimation_error",
                   "rms_torque"):
        assert result[metric] == expected[metric], metric


@pytest.mark.processes
def test_a_replayer_and_a_previous_runs_capture_change_no_figure_and_the_logs_count_the_replays(tmp_path: Path) -> None:
    scenario = load_scenario("paper-2link", ["duration=1"])
    key = write_key(tmp_path / "first.key", "first")
    first, captured, sent = attacked_run(tmp_path, scenario, "first", key)
    heard = {k.rsplit("/", 1)[1] for k, _, _ in captured} | {
        m.kind for k, payload, _ in captured if k.endswith("/batch") for m in BATCH_CODEC.decode(payload).messages}
    assert sent > 2 * scenario.steps and heard >= {"state", "torque", "telemetry", "truth", "event", "batch"}
    assert_figures_of_inproc(first, scenario)
    log = read_log(Path(first["mcap"]))
    end = next(e for e in log.events if e["kind"] == "end" and e["source"] == "plant")
    assert end["counts"]["replayed"] > 0 and end["counts"]["forged"] > 0  # Torques again; Telemetry as Torques
    assert end["counts"]["rejected"] == 0 and end["seq"] == scenario.steps
    said = {(e["source"], e["kind"]) for e in log.events}
    assert {("plant", "replayed"), ("controller", "replayed"), ("recorder", "replayed")} <= said
    recorder = next(e["detail"] for e in log.events if e["source"] == "recorder" and e["kind"] == "replayed"
                    and e["detail"].startswith("not logged"))
    # In lockstep the recorder takes States and Torques from the Batches, not from their keys: the
    # replays of those are the controller's and the plant's to drop (said above).
    assert all(kind in recorder for kind in ("event", "telemetry", "truth", "batch")), recorder
    assert [e["kind"] for e in log.events if e["source"] == "plant"].count("start") == 1

    # The key file of the first run is refused by name for another; under the same key bytes anyway,
    # the first run's capture, moved onto the second's keys, fails its tags (the run id is in them).
    reused = subprocess.run([sys.executable, "-m", "ctm.services.serve", "plant", "paper-2link", "--run", "second",
                             "--key-file", str(tmp_path / "first.key"), "--peer-timeout", "1"],
                            capture_output=True, text=True, timeout=120)
    assert reused.returncode == 2 and "first.key is the key of run first, not of run second" in reused.stderr
    second, _, _ = attacked_run(tmp_path, scenario, "second", key, captured, "first")
    assert_figures_of_inproc(second, scenario)
    second_log = read_log(Path(second["mcap"]))
    second_end = next(e for e in second_log.events if e["kind"] == "end" and e["source"] == "plant")
    assert second_end["seq"] == scenario.steps and second_end["detail"] == f"{scenario.steps} ticks"


@pytest.mark.processes
def test_strangers_tokens_before_and_during_a_run_change_nothing_and_are_logged(tmp_path: Path) -> None:
    """Tokens of a controller built from other messages and of a plant with another scenario, held
    by a stranger from before tick 0, and more that come and go mid-run: the run neither stops nor
    waits, its figures are the in-process run's, and the log names the tokens it ignored."""
    scenario = load_scenario("paper-2link", ["duration=2"])
    endpoint, run, key_file = f"tcp/127.0.0.1:{free_port()}", "strangers", tmp_path / "strangers.key"
    write_key(key_file, run)
    fakes = [token_key("controller", run, "none", "0123456789ab"), token_key("plant", run, "0123456789ab")]
    with zenoh.open(zenoh_config(connect=[endpoint], env={})) as stranger:
        held = [stranger.liveliness().declare_token(fake) for fake in fakes]
        with ThreadPoolExecutor(1) as pool:
            future = pool.submit(run_distributed, scenario, tmp_path, progress=False, run_id=run, endpoint=endpoint,
                                 key_file=key_file)
            deadline = time.monotonic() + 120
            while not list(stranger.info.peers_zid()) and time.monotonic() < deadline:
                time.sleep(0.05)
            while not future.done():  # mid-run: tokens that come and go
                token = stranger.liveliness().declare_token(token_key("recorder", run, "feedfacecafe"))
                time.sleep(0.2)
                token.undeclare()
            result = as_dict(future.result(timeout=300))
        for token in held:
            token.undeclare()
    assert_figures_of_inproc(result, scenario)
    log = read_log(Path(result["mcap"]))
    ignored = " ".join(e["detail"] for e in log.events if e["kind"] == "ignored")
    assert all(fake in ignored for fake in fakes), ignored
