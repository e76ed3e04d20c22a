"""Keys, Zenoh configs and the service node, with real Zenoh sessions on loopback (one process)."""

from __future__ import annotations

import json
import math
import time
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from ctm.common.auth import new_key
from ctm.common.keys import (KeyExprError, check_run_id, data_key, data_keys, parse_token, run_wildcard, token_key,
                         tokens_of_run)
from ctm.common.messages import CODECS, SCHEMA_HASH, Event, State, Telemetry, Torque
from ctm.apps.launch import free_port
from ctm.runtime.transport import PeerError, decode, non_finite_field, open_node, publisher_options, zenoh_config
from ctm.runtime.zconfig import unseen_hint
from loaded import wait_linked

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


def state(seq: int, q: list[float], **fields: object) -> State:
    """A State as a plant sends it before its first Torque is due: nothing applied yet."""
    return State(seq=seq, t=seq * 1e-3, q=q, safe=False, applied=[], applied_seq=-1, applied_as="initial",
                 misses=0, **fields)


def test_keys_of_a_run() -> None:
    assert data_key("r1", "state") == "ctm/r1/state"
    assert set(data_keys("r1").values()) == {f"ctm/r1/{k}" for k in ("state", "torque", "telemetry", "truth", "event")}
    assert run_wildcard("r1") == "ctm/r1/**"
    assert tokens_of_run("r1") == "ctm/alive/*/r1/*/*"
    assert parse_token(token_key("plant", "r1", "c5a255827090")) == ("plant", "r1", SCHEMA_HASH, "c5a255827090")


@pytest.mark.parametrize("bad", ["a/b", "*", "a**", "", "alive", "x y", "$", "q?"])
def test_run_ids_that_would_break_the_key_space_are_refused(bad: str) -> None:
    with pytest.raises(KeyExprError, match="run id"):
        check_run_id(bad)


def test_unknown_kind_and_foreign_token_are_refused() -> None:
    with pytest.raises(KeyExprError, match="unknown message kind"):
        data_key("r1", "velocity")
    with pytest.raises(KeyExprError, match="liveliness token"):
        parse_token("ctm/r1/state")


def test_embedded_config_is_a_loopback_peer_without_multicast() -> None:
    config = zenoh_config(env={})
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(config.get_json("connect/endpoints")) == []


def test_endpoints_override_the_file_and_the_environment(tmp_path: Path) -> None:
    file = tmp_path / "z.json5"
    file.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"] } }')
    from_env = zenoh_config(env={"ZENOH_CONFIG": str(file)})
    assert json.loads(from_env.get_json("mode")) == "client"
    overridden = zenoh_config(connect=["tcp/127.0.0.1:9"], listen=["tcp/127.0.0.1:0"], file=file, env={})
    assert json.loads(overridden.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    assert json.loads(overridden.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]


@pytest.mark.parametrize("path", sorted(DEPLOY.glob("**/*.json5")), ids=lambda p: str(p.relative_to(DEPLOY)))
def test_deploy_configs_are_valid_zenoh_configs(path: Path) -> None:
    # zenoh's parser rejects unknown fields and ACL message names, so this catches typos too.
    assert json.loads(zenoh_config(file=path, env={}).get_json("mode")) in ("router", "client")


def test_lockstep_blocks_and_realtime_puts_the_loop_first() -> None:
    assert publisher_options("truth", "lockstep")["congestion_control"] == zenoh.CongestionControl.BLOCK
    assert publisher_options("state", "realtime")["congestion_control"] == zenoh.CongestionControl.DROP
    assert publisher_options("event", "realtime")["congestion_control"] == zenoh.CongestionControl.BLOCK
    assert publisher_options("state", "realtime")["priority"] == zenoh.Priority.REAL_TIME
    assert "priority" not in publisher_options("telemetry", "realtime")


def test_decode_reports_garbage_instead_of_raising() -> None:
    message, why = decode("torque", b"\xc1 not msgpack")
    assert message is None and "undecodable torque" in why
    sent = Torque(seq=3, t=0.003, tau=[1.0, 2.0])
    assert decode("torque", CODECS["torque"].encode(sent)) == (sent, "")


def test_non_finite_fields_are_named() -> None:
    assert non_finite_field(state(1, [0.0, float("nan")])) == "q"
    assert non_finite_field(state(1, [0.0], rtt_us=float("inf"))) == "rtt_us"
    assert non_finite_field(state(1, [0.0])) == ""
    assert non_finite_field(state(1, [1e308, 1e308], dq=[0.0, 0.0])) == ""  # the sum overflows, no value does
    assert non_finite_field(Event(t=float("-inf"), source="plant", kind="end")) == "t"
    assert non_finite_field(Event(t=0.0, source="plant", kind="start", channels=["state"])) == ""


def first_non_finite(message: State | Telemetry) -> str:
    """The reference: every field of the message, value by value, in the schema's order."""
    for name in message.__struct_fields__:
        value = getattr(message, name)
        if isinstance(value, float) and not math.isfinite(value):
            return name
        if isinstance(value, list) and not all(math.isfinite(v) for v in value):
            return name
    return ""


FLOATS = st.floats(allow_nan=True, allow_infinity=True)
VECTORS = st.lists(FLOATS, max_size=7)


@settings(max_examples=300, deadline=None)
@given(q=VECTORS, applied=VECTORS, dq=st.none() | VECTORS, rtt_us=st.none() | FLOATS, t=FLOATS)
def test_the_non_finite_field_named_is_the_first_one_value_by_value(q, applied, dq, rtt_us, t) -> None:
    message = State(seq=1, t=t, q=q, safe=False, applied=applied, applied_seq=0, applied_as="command", misses=0,
                    dq=dq, rtt_us=rtt_us)
    assert non_finite_field(message) == first_non_finite(message)


@settings(max_examples=200, deadline=None)
@given(st.lists(VECTORS, min_size=7, max_size=7))
def test_the_non_finite_telemetry_field_is_named(vectors: list[list[float]]) -> None:
    message = Telemetry(seq=1, t=0.0, **dict(zip(("q_d", "dq_d", "q_hat", "dq_hat", "u", "u_psi", "tau"), vectors)))
    assert non_finite_field(message) == first_non_finite(message)


def pair(stack: ExitStack, run: str, peer: str = "controller", key: bytes | None | str = "same") -> tuple:
    """A plant-side node of `run` and one of `peer` (the controller), linked on a free loopback port,
    with one run key between them (`key` for the peer: another key, or None for none)."""
    endpoint, run_key = f"tcp/127.0.0.1:{free_port()}", new_key()
    plant = stack.enter_context(open_node("plant", run, "lockstep", zenoh_config(listen=[endpoint], env={}), run_key))
    other = stack.enter_context(open_node(peer, run, "lockstep", zenoh_config(connect=[endpoint], env={}),
                                          run_key if key == "same" else key))
    return plant, other, endpoint


def carried(peer_key: bytes | None | str) -> tuple[tuple[str, bytes, int, object], dict[str, str]]:
    """What a plant's node makes of a Torque sent by a controller's node holding `peer_key`, and
    which tokens it refused (a controller without the run's key never becomes its peer, so it sends
    until something arrives)."""
    with ExitStack() as stack:
        plant, controller, _ = pair(stack, "t-carry", key=peer_key)
        plant.subscribe(plant.keys["torque"])
        plant.announce()
        torques = controller.publisher("torque")
        controller.announce()
        if peer_key == "same":
            plant.wait_for(["controller"], 5.0)
            controller.wait_for(["plant"], 5.0)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            torques.put(CODECS["torque"].encode(Torque(seq=7, t=0.007, tau=[0.5])))
            if (item := plant.next(0.2)) is not None:
                break
        while "controller" not in plant.refused and peer_key != "same" and time.monotonic() < deadline:
            plant.next(0.1)
        return item, plant.refused


def test_nodes_find_each_other_and_carry_authenticated_messages() -> None:
    (kind, payload, received, origin), refused = carried("same")
    assert kind == "torque" and CODECS["torque"].decode(payload).tau == [0.5] and origin == ("controller", 0)
    assert received <= time.perf_counter_ns() and not refused


@pytest.mark.parametrize("peer_key", [None, b"\x01" * 32], ids=["no key", "another key"])
def test_a_message_without_the_runs_authenticator_is_marked_as_such(peer_key: bytes | None) -> None:
    (kind, payload, _, origin), refused = carried(peer_key)
    assert kind == "torque" and CODECS["torque"].decode(payload).tau == [0.5] and origin is None
    # Its token never counted, and the refusal names the key.
    assert "does the controller hold this run's key?" in refused["controller"]


def test_a_replayed_message_never_reaches_the_service_and_is_counted() -> None:
    with ExitStack() as stack:
        plant, controller, endpoint = pair(stack, "t-replay")
        plant.subscribe(plant.keys["torque"])
        captured = []
        replayer = stack.enter_context(zenoh.open(zenoh_config(connect=[endpoint], env={})))
        replayer.declare_subscriber("ctm/t-replay/torque", lambda sample: captured.append(
            (sample.payload.to_bytes(), sample.attachment.to_bytes())))
        plant.announce(), controller.announce()
        plant.wait_for(["controller"], 5.0)
        torques = controller.publisher("torque")
        deadline = time.monotonic() + 10.0
        while not captured and time.monotonic() < deadline:
            torques.put(CODECS["torque"].encode(Torque(seq=0, t=0.0, tau=[0.5])))
            time.sleep(0.05)
        payload, attachment = captured[-1]
        for _ in range(3):  # the capture re-sent unchanged, and on another channel
            replayer.put("ctm/t-replay/torque", payload, attachment=attachment)
        replayer.put("ctm/t-replay/state", payload, attachment=attachment)
        torques.put(CODECS["torque"].encode(Torque(seq=1, t=0.001, tau=[0.5])))
        # The replays come from another session than Torque 1, so they may be taken after it: take
        # what comes until all three are counted (or the wait is up), then a moment more.
        seqs, deadline = [], time.monotonic() + 30.0
        while plant.replayed["torque"] < 3 and time.monotonic() < deadline or seqs.count(1) == 0:
            if (item := plant.next(0.2)) is not None:
                seqs.append(CODECS["torque"].decode(item[1]).seq)
            assert time.monotonic() < deadline, (seqs, plant.replayed)
        while (item := plant.next(0.5)) is not None:
            seqs.append(CODECS["torque"].decode(item[1]).seq)
        assert seqs.count(1) == 1 and plant.replayed["torque"] == 3
        assert len(seqs) == len(set(zip(seqs, range(len(seqs)))))  # every one once: the sent ones, never a replay


def test_a_strangers_tokens_never_count_and_their_going_ends_nothing() -> None:
    with ExitStack() as stack:
        plant, controller, endpoint = pair(stack, "t-stranger")
        stranger = stack.enter_context(zenoh.open(zenoh_config(connect=[endpoint], env={})))
        wait_linked(plant.session, [stranger])  # so that its token is seen well inside the wait below
        fake = stranger.liveliness().declare_token(token_key("controller", "t-stranger", "none", "0123456789ab"))
        # The wait outlasts the handshake's retries (about a second) on a loaded machine too.
        with pytest.raises(PeerError, match="no controller for run t-stranger within 5 s: a controller's token was "
                                            "ignored: its holder did not answer the handshake"):
            plant.wait_for(["controller"], 5.0)
        controller.announce()
        plant.wait_for(["controller"], 5.0)
        plant.required = frozenset({"controller"})
        fake.undeclare()
        twin = stranger.liveliness().declare_token(controller.token)  # the controller's very token, held by a stranger
        twin.undeclare()
        assert plant.next(1.0) is None and plant.peers >= {"controller"}


def test_missing_peer_is_named_after_the_timeout() -> None:
    with open_node("plant", "t-alone", "lockstep", zenoh_config(env={})) as node:
        started = time.monotonic()
        with pytest.raises(PeerError, match="no controller and no recorder for run t-alone within 0.3 s"):
            node.wait_for(["controller", "recorder"], 0.3)
        assert time.monotonic() - started < 1.0


def test_peer_with_another_schema_is_refused_by_name() -> None:
    with ExitStack() as stack:
        plant, controller, _ = pair(stack, "t-schema")
        controller.token = token_key("controller", "t-schema", "none", "0123456789ab")  # built from other messages
        controller.announce()
        with pytest.raises(PeerError, match=f"speaks message schema 0123456789ab, this plant speaks {SCHEMA_HASH}"):
            plant.wait_for(["controller"], 5.0)


def test_required_peer_that_leaves_ends_the_wait() -> None:
    with ExitStack() as stack:
        plant, controller, _ = pair(stack, "t-gone")
        controller.announce()
        plant.wait_for(["controller"], 5.0)
        plant.required = frozenset({"controller"})
        controller.session.close()
        with pytest.raises(PeerError, match="the controller of run t-gone went away"):
            plant.next(5.0)


def test_a_session_that_sees_nothing_is_told_why_from_its_links() -> None:
    alone = zenoh_config(connect=[f"tcp/127.0.0.1:{free_port()}"], env={})
    with zenoh.open(alone) as session:
        assert unseen_hint(session, "peer").startswith("no Zenoh link at all")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh_config(file=DEPLOY / "router.json5", listen=[endpoint], env={})
    with zenoh.open(router), zenoh.open(zenoh_config(connect=[endpoint], env={})) as peer:
        deadline = time.monotonic() + 10
        while not list(peer.info.routers_zid()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "a Zenoh peer linked to a router only" in unseen_hint(peer, "peer")
        assert unseen_hint(peer, "client") == ""


def test_what_a_service_batches_is_taken_only_from_its_sealed_answer() -> None:
    with ExitStack() as stack:
        plant, recorder, endpoint = pair(stack, "t-batched", "recorder")
        controller = stack.enter_context(open_node("controller", "t-batched", "lockstep",
                                                   zenoh_config(connect=[endpoint], env={}), new_key()))
        plant.offer_batched(("state", "truth"))
        controller.offer_batched(("torque", "telemetry"))  # it holds another key: a stranger
        for node in (plant, recorder, controller):
            node.announce()
        recorder.wait_for(["plant"], 5.0)
        assert recorder.batched_by("plant") == {"state", "truth"}
        assert recorder.batched_by("controller") == frozenset()  # its answer proves nothing
        assert recorder.batched_by("injector") == frozenset()  # no such service: nothing batched
