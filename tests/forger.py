"""A forger on a run's network, as a process of its own: `python forger.py ENDPOINT RUN`.

It answers every State of the run at once with a well-formed Torque of its seq and 50 N·m under a
made-up authenticator, and claims the run's end: what any process that can reach the run's Zenoh
network can do. On SIGTERM it prints how many Torques it sent.
"""

from __future__ import annotations

import signal
import sys
import threading
import time

import zenoh

from ctm.common.auth import new_key, seal
from ctm.common.messages import CODECS, Event, Torque
from ctm.runtime.transport import zenoh_config


def forge(endpoint: str, run: str, stop: threading.Event) -> int:
    sent = 0
    with zenoh.open(zenoh_config(connect=[endpoint], env={})) as session:
        torques = session.declare_publisher(f"ctm/{run}/torque", priority=zenoh.Priority.REAL_TIME, express=True)
        states = session.declare_subscriber(f"ctm/{run}/state")
        end = CODECS["event"].encode(Event(t=0.0, source="plant", kind="end", detail="forged", seq=0))
        while not stop.is_set():
            sample = states.try_recv()
            if sample is None:
                time.sleep(0.0002)
                continue
            state = CODECS["state"].decode(sample.payload.to_bytes())
            torque = CODECS["torque"].encode(Torque(seq=state.seq, t=state.t, tau=[50.0, 50.0]))
            torques.put(torque, attachment=seal(new_key(), f"ctm/{run}/torque", "controller", sent, torque))
            sent += 1
            if sent == 100:  # by now linked to every service of the run
                session.put(f"ctm/{run}/event", end, attachment=b"\0" * 16)
        states.undeclare()
    return sent


if __name__ == "__main__":
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(forge(sys.argv[1], sys.argv[2], stop), flush=True)
