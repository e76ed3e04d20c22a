"""The gateway contract's state machine: checks, clamps, deadline misses, watchdog."""

import math

import numpy as np

from common.gateway import Gateway, Limits
from common.messages import Torque

LIMITS = Limits(torque=np.array([10.0, 5.0]), rate=1000.0, watchdog_misses=3, watchdog_timeout=1.0)
SAFE = np.array([0.5, 0.25])


def gateway() -> Gateway:
    return Gateway(LIMITS, 1e-3, np.zeros(2))


def test_valid_torque_is_applied_within_the_rate_limit():
    g = gateway()
    assert np.allclose(g.decide(Torque(0, [0.5, -0.2]), 0, SAFE).tau, [0.5, -0.2])
    d = g.decide(Torque(1, [9.0, -9.0]), 1, SAFE)  # 1000 N·m/s × 1 ms = 1 N·m per tick
    assert np.allclose(d.tau, [1.5, -1.2]) and g.counts["clamped"] == 1


def test_torque_limit_clamps():
    g = Gateway(Limits(np.array([10.0, 5.0]), 0.0, 3, 1.0), 1e-3, np.zeros(2))
    assert np.allclose(g.decide(Torque(0, [50.0, -50.0]), 0, SAFE).tau, [10.0, -5.0])


def test_malformed_torques_are_rejected_counted_and_the_last_one_held():
    g = Gateway(Limits(np.array([10.0, 5.0]), 1000.0, 10, 1.0), 1e-3, np.zeros(2))
    g.decide(Torque(0, [0.5, 0.5]), 0, SAFE)
    for k, bad in enumerate([Torque(1, [1.0]), Torque(2, [math.nan, 0.0]), Torque(7, [0.1, 0.1])], start=1):
        d = g.decide(bad, k, SAFE)
        assert np.allclose(d.tau, [0.5, 0.5])
        assert d.events and d.events[0][0] == "rejected"
    assert g.counts["rejected"] == 3
    assert "seq 7 where 3 was due" in d.events[0][1] and not d.safe


def test_watchdog_trips_after_consecutive_misses_and_stays_safe_until_rearmed():
    g = gateway()
    g.decide(Torque(0, [0.5, 0.5]), 0, SAFE)
    assert not g.decide(None, 1, SAFE).safe and not g.decide(None, 2, SAFE).safe
    tripped = g.decide(None, 3, SAFE)
    assert tripped.safe and tripped.events[0][0] == "watchdog" and np.allclose(tripped.tau, SAFE)
    # A valid torque does not leave the safe state by itself.
    assert g.decide(Torque(4, [2.0, 2.0]), 4, SAFE).safe
    g.rearm()
    assert not g.decide(Torque(5, [0.6, 0.6]), 5, SAFE).safe


def test_watchdog_trips_on_time_without_a_valid_torque():
    g = Gateway(Limits(np.array([10.0, 5.0]), 0.0, 1000, 0.005), 1e-3, np.zeros(2))
    results = [g.decide(Torque(k, [1.0]), k, SAFE).safe for k in range(6)]  # all malformed
    assert results == [False, False, False, False, True, True]
