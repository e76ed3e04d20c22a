"""Aggregation of results: flattening per joint, grouping with list values, spread, reductions."""

from __future__ import annotations

import math

import pytest

from ctm.common.statistics import differing, dotted, flatten, group, reduction, spread


def test_flatten_gives_a_column_per_joint_and_per_nested_key() -> None:
    result = {"method": "PM", "rms_torque": [1.0, 2.0], "rtt_us": {"p50": 90.0}, "rms_velocity_estimation_error": None}
    assert flatten(result) == {"method": "PM", "rms_torque.j1": 1.0, "rms_torque.j2": 2.0, "rtt_us.p50": 90.0}


def test_dotted_and_differing_name_scenario_paths() -> None:
    a = {"control": {"method": "PM", "wc": 10.0}, "disturbance": {"seed": 0}, "name": "x"}
    b = {"control": {"method": "OB", "wc": 10.0}, "disturbance": {"seed": 1}, "name": "x"}
    assert dotted(a) == {"control.method": "PM", "control.wc": 10.0, "disturbance.seed": 0, "name": "x"}
    assert differing([a, b], ignore=["control.method"]) == ["disturbance.seed"]


def test_group_keeps_first_seen_order_and_accepts_list_values() -> None:
    rows = [{"m": [1.0, 2.0], "v": 1}, {"m": [3.0, 4.0], "v": 2}, {"m": [1.0, 2.0], "v": 3}]
    assert group(rows, ["m"]) == [(([1.0, 2.0],), [rows[0], rows[2]]), (([3.0, 4.0],), [rows[1]])]


def test_spread_is_mean_and_sample_std_of_the_finite_values() -> None:
    s = spread([1.0, 3.0, math.nan, None])
    assert (s.mean, s.std, s.low, s.high, s.n) == (2.0, pytest.approx(math.sqrt(2.0)), 1.0, 3.0, 2)
    assert str(s) == "2.0000 ± 1.4142" and str(spread([0.5])) == "0.5000" and str(spread([])) == "—"


def test_reduction_reads_as_the_paper_does() -> None:
    assert reduction(0.1364, 0.2221) == pytest.approx(38.6, abs=0.1)  # Table I, joint 1
    assert reduction(2.0, 1.0) == -100.0 and math.isnan(reduction(1.0, 0.0))
