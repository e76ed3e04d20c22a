"""How many runs a local campaign keeps at once over Zenoh: chosen by the throughput it measures."""

from __future__ import annotations

import pytest

from ctm.apps.pool import Local, Throughput


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def feed(chosen: Throughput, clock: Clock, seconds_per_run: dict[int, float], runs: int) -> list[int]:
    """Finish `runs` runs of 1 simulated second, each level's runs `seconds_per_run[level]` apart; the levels seen."""
    levels = []
    for _ in range(runs):
        levels.append(chosen.level)
        clock.now += seconds_per_run[chosen.level]
        chosen.finished(1.0)
    return levels


def test_it_climbs_while_a_level_up_finishes_more_and_settles_on_the_best_measured() -> None:
    clock = Clock()
    chosen = Throughput(2, 8, clock)
    # Runs per second: 2 at a time 1.0, 3 at a time 1.25, 4 at a time 1.27 (less than 5 % more): 4 is
    # the best measured, and no level above it is tried.
    levels = feed(chosen, clock, {2: 1.0, 3: 0.8, 4: 1 / 1.27, 5: 0.1}, 20)
    assert levels[:9] == [2, 2, 3, 3, 3, 4, 4, 4, 4] and chosen.settled and set(levels[9:]) == {4}
    assert chosen.rates == pytest.approx({2: 1.0, 3: 1.25, 4: 1.27})


def test_a_level_that_does_worse_sends_it_back_to_the_one_below() -> None:
    clock = Clock()
    chosen = Throughput(2, 8, clock)
    levels = feed(chosen, clock, {2: 1.0, 3: 1.5}, 12)
    assert chosen.settled and chosen.level == 2 and levels[5:] == [2] * 7


def test_it_stops_at_the_most_it_may_run_and_a_fixed_number_never_moves() -> None:
    clock = Clock()
    chosen = Throughput(1, 3, clock)
    feed(chosen, clock, {1: 1.0, 2: 0.4, 3: 0.2}, 10)
    assert chosen.settled and chosen.level == 3
    fixed = Throughput(2, 2, clock)
    assert feed(fixed, clock, {2: 1.0}, 5) == [2] * 5 and fixed.settled


def test_only_a_zenoh_campaign_without_workers_given_is_chosen_by_throughput() -> None:
    assert not Local("zenoh").throughput().settled
    assert Local("zenoh", 3).throughput().level == 3 and Local("zenoh", 3).throughput().settled
    assert Local("inproc").throughput().settled
    assert "by measured throughput" in str(Local("zenoh")) and str(Local("zenoh", 3)) == "zenoh, 3 at a time"
