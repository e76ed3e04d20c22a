"""A controller written from docs/distributed.md alone, as an engineer outside ctm would write one:
it imports nothing of ctm, only Zenoh, a MessagePack codec and hashlib. It tracks the scenario's
reference with a PD law on a differenced velocity (a controller of its own, not the paper's), in a
lockstep run of ctm's plant and recorder.

    python foreign_controller.py --connect tcp/127.0.0.1:PORT --key-file FILE

It exits 0 after the plant's token goes, 1 (saying why) if the plant never proves the run key.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import json
import math
import queue
import secrets
import sys
import time
from typing import Callable

import msgspec
import zenoh

TAG, COUNTER = 16, 8  # the seal: tag ‖ counter ‖ sender
SENDER = "controller"
KP, KD = 40.0, 4.0  # [N·m/rad], [N·m·s/rad]: a law of its own


def per_joint(value: float | list[float], n: int) -> list[float]:
    return list(value) if isinstance(value, list) else [float(value)] * n


def reference(scenario: dict, first_q: list[float]) -> Callable[[float], tuple[list[float], list[float]]]:
    """t → (q_d, q̇_d), as docs/distributed.md's *The reference* gives it."""
    tr, n = scenario["trajectory"], len(first_q)
    if tr["start"] == "zero":
        start = [0.0] * n
    else:
        start = first_q if scenario["initial"]["q"] is None else per_joint(scenario["initial"]["q"], n)
    target = tr["target"] or [a + b for a, b in zip(start, per_joint(tr["offset"], n))]

    def at(t: float) -> tuple[list[float], list[float]]:
        if tr["kind"] == "hold":
            return start, [0.0] * n
        if tr["kind"] == "quintic":
            s = min(max(t / tr["duration"], 0.0), 1.0)
            ds = (30 * s**2 - 60 * s**3 + 30 * s**4) / tr["duration"] if t < tr["duration"] else 0.0
            s = 10 * s**3 - 15 * s**4 + 6 * s**5
            return [a + (b - a) * s for a, b in zip(start, target)], [(b - a) * ds for a, b in zip(start, target)]
        if tr["kind"] == "exponential":
            q, dq = [], []
            for a, b, tc in zip(start, target, per_joint(tr["time_constant"], n)):
                x, lam = t / tc, 1.0 / tc
                q.append(a + (b - a) * (1.0 - (1.0 + x + 0.5 * x * x) * math.exp(-x)))
                dq.append((b - a) * lam * 0.5 * x * x * math.exp(-x))
            return q, dq
        w = 2.0 * math.pi / tr["period"]  # fourier
        q = [a + sum(sj * math.sin(l * w * t) + cj * (math.cos(l * w * t) - 1.0)
                     for l, (sj, cj) in enumerate(zip(sine, cosine), start=1))
             for a, sine, cosine in zip(start, tr["sine"], tr["cosine"])]
        dq = [sum(l * w * (sj * math.cos(l * w * t) - cj * math.sin(l * w * t))
                  for l, (sj, cj) in enumerate(zip(sine, cosine), start=1))
              for sine, cosine in zip(tr["sine"], tr["cosine"])]
        return q, dq

    return at


def tag(key: bytes, channel: str, sender: str, counter: bytes, payload: bytes) -> bytes:
    data = channel.encode() + b"\0" + sender.encode() + b"\0" + counter + payload
    return hashlib.blake2b(data, digest_size=TAG, key=key).digest()


def seal(key: bytes, channel: str, sender: str, counter: int, payload: bytes) -> bytes:
    packed = counter.to_bytes(COUNTER, "big")
    return tag(key, channel, sender, packed, payload) + packed + sender.encode()


def opened(key: bytes, channel: str, payload: bytes, attachment: bytes | None) -> tuple[str, int] | None:
    """(sender, counter) of a message whose seal holds; None otherwise."""
    if attachment is None or len(attachment) <= TAG + COUNTER:
        return None
    packed, sender = attachment[TAG:TAG + COUNTER], attachment[TAG + COUNTER:].decode(errors="replace")
    if not hmac.compare_digest(attachment[:TAG], tag(key, channel, sender, packed, payload)):
        return None
    return sender, int.from_bytes(packed, "big")


class Controller:
    def __init__(self, session: zenoh.Session, key: bytes, run: str) -> None:
        self.session, self.key, self.run = session, key, run
        self.inbox: queue.Queue[tuple[str, bytes, bytes | None]] = queue.Queue()
        self.newest: dict[tuple[str, str], int] = {}  # (channel, sender) → the newest counter taken
        self.counters = {"torque": 0, "telemetry": 0}
        self.scenario_json = b""
        self.token = ""

    def key_of(self, kind: str) -> str:
        return f"ctm/{self.run}/{kind}"

    def plant_scenario(self, within: float) -> tuple[bytes, str]:
        """The plant's scenario (JSON) and its token key, from a reply sealed with the run key."""
        deadline = time.monotonic() + within
        while time.monotonic() < deadline:
            for token in self.session.liveliness().get(f"ctm/alive/plant/{self.run}/*/*", timeout=1.0):
                if token.ok is None:
                    continue
                plant = str(token.ok.key_expr)
                nonce = secrets.token_bytes(COUNTER)
                channel = self.key_of("scenario/plant")
                for reply in self.session.get(channel, payload=nonce, timeout=2.0, target=zenoh.QueryTarget.ALL,
                                              consolidation=zenoh.ConsolidationMode.NONE):
                    if reply.ok is None:
                        continue
                    payload = reply.ok.payload.to_bytes()
                    attachment = None if reply.ok.attachment is None else reply.ok.attachment.to_bytes()
                    if opened(self.key, channel, payload, attachment) == (plant, int.from_bytes(nonce, "big")):
                        return payload, plant
            time.sleep(0.1)
        sys.exit(f"foreign controller: no plant of run {self.run} proved the run key within {within:g} s")

    def answer_handshake(self, query: zenoh.Query) -> None:
        asked = query.payload.to_bytes() if query.payload is not None else b""
        nonce = int.from_bytes(asked, "big") if len(asked) == COUNTER else 0
        channel = self.key_of("scenario/controller")
        query.reply(channel, self.scenario_json, attachment=seal(self.key, channel, self.token, nonce, self.scenario_json))

    def receive(self, sample: zenoh.Sample) -> None:
        attachment = None if sample.attachment is None else sample.attachment.to_bytes()
        self.inbox.put((str(sample.key_expr), sample.payload.to_bytes(), attachment))

    def taken(self, channel: str, payload: bytes, attachment: bytes | None) -> bool:
        """The seal holds and its counter is above the newest taken from that sender on that channel."""
        origin = opened(self.key, channel, payload, attachment)
        if origin is None:
            return False
        sender, counter = origin
        if (channel, sender) in self.newest and counter <= self.newest[(channel, sender)]:
            return False
        self.newest[(channel, sender)] = counter
        return True

    def put(self, publisher: zenoh.Publisher, kind: str, message: dict) -> None:
        payload = msgspec.msgpack.encode(message)
        publisher.put(payload, attachment=seal(self.key, self.key_of(kind), SENDER, self.counters[kind], payload))
        self.counters[kind] += 1


def track(controller: Controller, scenario: dict) -> None:
    """Answer every State with a Torque and its Telemetry until the last tick or the plant's end Event."""
    block = zenoh.CongestionControl.BLOCK  # lockstep: the log must lose nothing
    torques = controller.session.declare_publisher(controller.key_of("torque"), congestion_control=block)
    telemetry = controller.session.declare_publisher(controller.key_of("telemetry"), congestion_control=block)
    rate = scenario["clock"]["rate"]
    steps, period = round(scenario["duration"] * rate), 1.0 / rate
    desired, previous = None, None
    while True:
        channel, payload, attachment = controller.inbox.get()
        if not controller.taken(channel, payload, attachment):
            continue
        message = msgspec.msgpack.decode(payload)
        if channel.endswith("/event"):
            if message["source"] == "plant" and message["kind"] in ("end", "aborted"):
                return
            continue
        q = message["q"]
        desired = desired or reference(scenario, q)
        q_d, dq_d = desired(message["t"])
        velocity = [0.0] * len(q) if previous is None else [(a - b) / period for a, b in zip(q, previous)]
        previous = q
        tau = [KP * (r - x) + KD * (dr - v) for r, x, dr, v in zip(q_d, q, dq_d, velocity)]
        controller.put(torques, "torque", {"seq": message["seq"], "t": message["t"], "tau": tau})
        zeros = [0.0] * len(q)
        controller.put(telemetry, "telemetry", {"seq": message["seq"], "t": message["t"], "q_d": q_d, "dq_d": dq_d,
                                                "q_hat": q, "dq_hat": velocity, "u": zeros, "u_psi": zeros, "tau": tau})
        if message["seq"] == steps - 1:
            return


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True)
    parser.add_argument("--key-file", required=True)
    args = parser.parse_args()
    key_hex, run = open(args.key_file).read().split()
    config = zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "connect": {"endpoints": [args.connect]},
        "listen": {"endpoints": ["tcp/127.0.0.1:0"]},  # the recorder must reach it too
        "scouting": {"multicast": {"enabled": False}}}))
    with zenoh.open(config) as session:
        controller = Controller(session, bytes.fromhex(key_hex), run)
        for kind in ("state", "event"):
            session.declare_subscriber(controller.key_of(kind), controller.receive)
        controller.scenario_json, plant = controller.plant_scenario(within=60.0)
        scenario = json.loads(controller.scenario_json)
        schema = plant.split("/")[4]
        controller.token = f"ctm/alive/controller/{run}/{schema}/{hashlib.sha256(controller.scenario_json).hexdigest()[:12]}"
        session.declare_queryable(controller.key_of("scenario/controller"), controller.answer_handshake)
        token = session.liveliness().declare_token(controller.token)
        track(controller, scenario)
        while any(reply.ok is not None for reply in session.liveliness().get(plant, timeout=1.0)):
            time.sleep(0.1)  # leave after the plant
        token.undeclare()


if __name__ == "__main__":
    main()
