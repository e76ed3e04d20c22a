"""The gateway contract's state machine: checks, clamps, deadline misses, watchdog."""

import math

import numpy as np

from ctm.common.gateway import Gateway, Limits
from ctm.common.messages import Torque

LIMITS = Limits(torque=np.array([10.0, 5.0]), rate=1000.0, watchdog_misses=3, watchdog_timeout=1.0)


def gateway(limits: Limits = LIMITS) -> Gateway:
    return Gateway(limits, 1e-3, np.zeros(2))


def torque(seq: int, tau: list[float]) -> Torque:
    return Torque(seq=seq, t=seq * 1e-3, tau=tau)


def test_valid_torque_is_applied_within_the_rate_limit():
    g = gateway()
    first = g.decide(torque(0, [0.5, -0.2]), 0)
    assert np.allclose(first.tau, [0.5, -0.2]) and (first.seq, first.applied_as) == (0, "command")
    d = g.decide(torque(1, [9.0, -9.0]), 1)  # 1000 N·m/s × 1 ms = 1 N·m per tick
    assert np.allclose(d.tau, [1.5, -1.2]) and g.counts["clamped"] == 1
    assert (d.seq, d.applied_as) == (1, "clamped")


def test_torque_limit_clamps():
    g = gateway(Limits(np.array([10.0, 5.0]), 0.0, 3, 1.0))
    assert np.allclose(g.decide(torque(0, [50.0, -50.0]), 0).tau, [10.0, -5.0])


def test_malformed_torques_are_rejected_counted_and_the_last_one_held():
    g = gateway(Limits(np.array([10.0, 5.0]), 1000.0, 10, 1.0))
    g.decide(torque(0, [0.5, 0.5]), 0)
    for k, bad in enumerate([torque(1, [1.0]), torque(2, [math.nan, 0.0]), torque(7, [0.1, 0.1])], start=1):
        d = g.decide(bad, k)
        assert np.allclose(d.tau, [0.5, 0.5]) and (d.seq, d.applied_as) == (0, "held")
        assert d.events and d.events[0][0] == "rejected"
    assert g.counts["rejected"] == 3
    assert "seq 7 where 3 was due" in d.events[0][1] and not d.safe


def test_watchdog_trips_after_consecutive_misses_and_stays_safe_until_rearmed():
    g = gateway()
    g.decide(torque(0, [0.5, 0.5]), 0)
    assert not g.decide(None, 1).safe and not g.decide(None, 2).safe
    tripped = g.decide(None, 3)
    assert tripped.safe and tripped.tau is None and tripped.events[0][0] == "watchdog"
    assert (tripped.seq, tripped.applied_as) == (-1, "safe")
    g.holding(np.array([0.2, 0.1]))  # what the drive's safe state applies
    # A valid torque does not leave the safe state by itself.
    assert g.decide(torque(4, [2.0, 2.0]), 4).safe
    g.rearm()
    back = g.decide(torque(5, [0.6, 0.6]), 5)
    # Out of the safe state, rate-limited from the torque the drive held there.
    assert not back.safe and np.allclose(back.tau, [0.6, 0.6]) and g.counts["rearmed"] == 1
    assert np.allclose(g.decide(torque(6, [5.0, 5.0]), 6).tau, [1.6, 1.6])


def test_watchdog_trips_on_time_without_a_valid_torque():
    g = gateway(Limits(np.array([10.0, 5.0]), 0.0, 1000, 0.005))
    results = [g.decide(torque(k, [1.0]), k).safe for k in range(6)]  # all malformed
    assert results == [False, False, False, False, True, True]


def test_before_the_first_torque_the_initial_torque_is_held():
    g = Gateway(LIMITS, 1e-3, np.array([0.3, 0.1]))
    d = g.initial()
    assert np.allclose(d.tau, [0.3, 0.1]) and (d.seq, d.applied_as) == (-1, "initial")
    assert np.allclose(g.decide(torque(0, [3.0, 0.1]), 0).tau, [1.3, 0.1])  # the rate limit starts there
