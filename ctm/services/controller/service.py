"""The controller process: the core's ControllerSide behind Zenoh.

Event-driven, with no timer of its own: each State in gives one Torque and one Telemetry out,
so whoever publishes State (a simulator or a drive gateway) sets the pace. It subscribes to
State only, never to Truth. In lockstep what the recorder reads goes in Batches
(transport.Batcher), sent every BATCH_TICKS ticks, after the run's last Torque and when the
controller stops: its Telemetry, which only the recorder reads, and each Torque as it was put for
the plant (the recorder, told so, does not subscribe to Torque then). A State it cannot use is
reported as an Event and skipped; a replayed one never reaches it (the node drops it), and what
was dropped so is told in an Event before the last Torque goes, or when the plant ends the run.
"""

from __future__ import annotations

import sys
import time

import zenoh

from ctm.common.loop import ControllerSide
from ctm.common.messages import CODECS, State
from ctm.common.scenario import Scenario
from ctm.runtime.transport import Batched, Batcher, Node, Signed, decode, non_finite_field, open_node

FINISH_TIMEOUT_S = 60.0  # how long the controller waits for the plant to end the run
# The plant's end Event travels at data priority and may overtake the last States (real-time
# priority): answer what still comes for this long.
END_GRACE_S = 0.2


def state_problem(state: State, dof: int) -> str:
    """Why the controller cannot use `state` ("" if it can)."""
    for name, values in (("q", state.q), ("dq", state.dq), ("applied", state.applied or None)):
        if values is not None and len(values) != dof:
            return f"State {state.seq}: {len(values)} values of {name} for {dof} joints"
    field = non_finite_field(state)
    return f"State {state.seq}: non-finite {field}" if field else ""


def run_over(payload: bytes) -> bool:
    """Whether an Event is the plant's end (or abort) of the run."""
    event, _ = decode("event", payload)
    return event is not None and event.source == "plant" and event.kind in ("end", "aborted")


def tell_replays(node, t: float) -> None:
    """The replays the node dropped, in one Event (none: nothing to tell)."""
    if node.replayed:
        node.event(t, "replayed", f"dropped as replays: {node.replay_tally()}")


def main(scenario: Scenario, config: zenoh.Config, run: str, key: bytes, peer_timeout: float = 10.0) -> None:
    """Serve one run as its controller, until it has answered the run's last State or the plant
    has ended the run (a realtime link may have dropped the last States)."""
    controller = ControllerSide(scenario)
    dof = controller.law.robot.dof
    last = scenario.steps - 1
    with open_node("controller", run, scenario.clock.mode, config, key, scenario) as node:
        node.subscribe(node.keys["state"])
        node.subscribe(node.keys["event"])
        batch = Batcher(node) if scenario.clock.mode == "lockstep" else None
        torques = node.publisher("torque")
        telemetry = node.publisher("telemetry") if batch is None else batch.publisher("telemetry")
        if batch is not None:
            node.offer_batched(("torque", "telemetry"))
        node.announce()
        node.wait_for(("plant",), peer_timeout)
        node.required = frozenset({"plant"})
        try:
            answer(node, controller, dof, last, torques, telemetry, batch)
        finally:
            if batch is not None:
                batch.flush()
        # Leave after the plant, so that our token's removal cannot overtake the last Torque.
        if not node.wait_gone("plant", FINISH_TIMEOUT_S):
            print(f"controller: the plant of run {run} did not end within {FINISH_TIMEOUT_S:g} s", file=sys.stderr)


def answer(node: Node, controller: ControllerSide, dof: int, last: int, torques: Signed, telemetry: Signed | Batched,
           batch: Batcher | None) -> None:
    """Answer every State until the run's last (seq `last`), or until the plant's end of the run
    and END_GRACE_S after it."""
    encode_torque, encode_telemetry = CODECS["torque"].encode, CODECS["telemetry"].encode
    over_by = None  # once the plant has ended the run: how long its last States may still come
    forged = 0
    while (item := node.next(None if over_by is None else max(0.0, over_by - time.monotonic()))) is not None:
        kind, payload, _, authentic = item
        if not authentic:  # not from the run's plant: a State never steered, an Event never ended the run
            forged += 1
            if forged == 1:
                node.event(0.0, "forged", f"a message on {kind} without the run's authenticator: ignored (any more too)")
            continue
        if kind == "event":
            if over_by is None and run_over(payload):
                over_by = time.monotonic() + END_GRACE_S
                tell_replays(node, 0.0)
                node.required = frozenset()  # the plant may now leave: the run is over
            continue
        state, why = decode("state", payload)
        why = why or state_problem(state, dof)
        if why:
            node.event(0.0 if state is None else state.t, "rejected", why, -1 if state is None else state.seq)
            continue
        torque, telemetry_message = controller.step(state)
        if state.seq == last:
            tell_replays(node, state.t)
        payload = encode_torque(torque)
        sealed = torques.put(payload)
        telemetry.put(encode_telemetry(telemetry_message))
        if batch is not None:
            batch.add("torque", payload, sealed)
            batch.tick()
        if state.seq == last:  # not >=: a stray State from outside must not end the run
            break
