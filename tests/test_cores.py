"""The processors a local run's services are given (ctm/runtime/cores.py)."""

from __future__ import annotations

import multiprocessing
from pathlib import Path

import pytest

from ctm.runtime.cores import lockstep_cores


def test_a_lockstep_runs_plant_and_controller_share_one_processor_and_the_recorder_has_the_others(tmp_path: Path) -> None:
    with lockstep_cores("lockstep", {0, 1, 2}, tmp_path) as cpus:
        assert cpus["plant"] == cpus["controller"] and len(cpus["plant"]) == 1
        assert cpus["recorder"] == {0, 1, 2} - cpus["plant"]


def test_runs_at_once_take_the_processors_the_fewest_chains_hold_and_give_them_back(tmp_path: Path) -> None:
    with lockstep_cores("lockstep", {0, 1}, tmp_path) as first, lockstep_cores("lockstep", {0, 1}, tmp_path) as second:
        assert first["plant"] != second["plant"]
        with lockstep_cores("lockstep", {0, 1}, tmp_path) as third:
            assert third["plant"] in (first["plant"], second["plant"])
    with lockstep_cores("lockstep", {0, 1}, tmp_path) as again, lockstep_cores("lockstep", {0, 1}, tmp_path) as other:
        assert {*again["plant"], *other["plant"]} == {0, 1}, "every chain was given back"


def hold_a_chain(slots: Path, taken, release) -> None:
    with lockstep_cores("lockstep", {0, 1}, slots) as cpus:
        taken.put(min(cpus["plant"]))
        release.wait(30)


@pytest.mark.processes
def test_launchers_in_other_processes_see_each_others_chains_and_a_dead_ones_go(tmp_path: Path) -> None:
    """A campaign's worker processes, each with a run: the second chain goes to the other processor;
    a launcher that died (killed, no cleanup) holds nothing."""
    spawn = multiprocessing.get_context("spawn")
    taken, release = spawn.Queue(), spawn.Event()
    holder = spawn.Process(target=hold_a_chain, args=(tmp_path, taken, release))
    holder.start()
    try:
        held = taken.get(timeout=30)
        with lockstep_cores("lockstep", {0, 1}, tmp_path) as here:
            assert here["plant"] == {1 - held}
    finally:
        holder.kill()
        holder.join(30)
    with lockstep_cores("lockstep", {0, 1}, tmp_path) as first, lockstep_cores("lockstep", {0, 1}, tmp_path) as second:
        assert {*first["plant"], *second["plant"]} == {0, 1}


def test_realtime_and_a_single_processor_are_left_to_the_os(tmp_path: Path) -> None:
    with lockstep_cores("realtime", {0, 1}, tmp_path) as realtime, lockstep_cores("lockstep", {3}, tmp_path) as alone:
        assert realtime is None and alone is None
