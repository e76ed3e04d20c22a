"""Settings for tests that run on the wall clock and must pass on a loaded 2-core machine.

Such a test asserts logic (the run goes to its end, the safe state is entered, the log is whole),
never timing: it runs at a rate a loaded machine holds and with a watchdog that does not trip on
the misses of a busy machine, unless the watchdog is what the test is about. Timing figures at
1 kHz belong to `ctm bench` and benchmarks/."""

from __future__ import annotations

RATE_HZ = 250.0
PATIENT = ("gateway.watchdog_misses=250", "gateway.watchdog_timeout=1.0")  # 1 s of misses at 250 Hz
LOADED = (f"clock.rate={RATE_HZ:g}", *PATIENT)


def sets(*assignments: str) -> list[str]:
    """`--set A --set B …` for `ctm run`."""
    return [arg for assignment in assignments for arg in ("--set", assignment)]
