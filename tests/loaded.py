"""Settings for tests that run on the wall clock and must pass on a loaded 2-core machine.

Such a test asserts logic (the run goes to its end, the safe state is entered, the log is whole),
never timing: it runs at a rate a loaded machine holds and with a watchdog that does not trip on
the misses of a busy machine, unless the watchdog is what the test is about. Timing figures at
1 kHz belong to `ctm bench` and benchmarks/."""

from __future__ import annotations

import time

import zenoh

RATE_HZ = 250.0
PATIENT = ("gateway.watchdog_misses=250", "gateway.watchdog_timeout=1.0")  # 1 s of misses at 250 Hz
LOADED = (f"clock.rate={RATE_HZ:g}", *PATIENT)


def sets(*assignments: str) -> list[str]:
    """`--set A --set B …` for `ctm run`."""
    return [arg for assignment in assignments for arg in ("--set", assignment)]


def wait_linked(session: zenoh.Session, others: list[zenoh.Session], timeout: float = 10.0) -> None:
    """Until `session` has a link of its own to each of `others`. Peers do not forward for each
    other, and on a loaded machine gossip completes the mesh later than a test's first message."""
    wanted = {str(other.info.zid()) for other in others}
    deadline = time.monotonic() + timeout
    while not wanted <= (linked := {str(zid) for zid in session.info.peers_zid()}):
        assert time.monotonic() < deadline, f"gossip linked {session.info.zid()} to {linked}, not to all of {wanted}"
        time.sleep(0.01)
