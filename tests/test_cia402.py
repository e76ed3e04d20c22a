"""The CiA 402 drive: its pure parts, then against emulated servos in a process of their own on a
python-can udp_multicast bus (a random group and port per test), with canopen at both ends and,
for whole runs, the three services over Zenoh and the MCAP read back.

Runs here tick at 250 Hz: 1 kHz through python-can's udp_multicast is beyond a loaded 2-core
machine (benchmarks/cia402.py measures what it sustains)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from canopen.profiles.p402 import BaseNode402, State402

from ctm.common.scenario import ScenarioError, load_scenario
from ctm.runtime.log import read_log
from ctm.services.cia402.dictionary import RPDOS, TPDOS, map_pdos, servo_dictionary
from ctm.services.cia402.drive import Cia402Drive, trouble, unfit_rated
from ctm.services.cia402.emulator import Process, motion
from ctm.services.cia402.power import (ENABLED, FAULT, QUICK_STOP, READY, SWITCH_ON_DISABLED, SWITCHED_ON, command_of,
                                   next_state, statusword)
from ctm.services.cia402.settings import (default_rated_torque, from_increments, from_per_mille, settings_of,
                                      to_increments, to_per_mille)
from test_services import PATIENT_WATCHDOG, assert_all_end_cleanly, started_run, stop_controller_for

RATE = ("clock.rate=250",)


def options(**values: object) -> list[str]:
    return [f"plant.options.{key}={value}" for key, value in values.items()]


def sets_of(assignments: list[str]) -> list[str]:
    return [arg for assignment in assignments for arg in ("--set", assignment)]


# --- the pure parts ---------------------------------------------------------------------------

@pytest.mark.parametrize(("sets", "message"), [
    (options(chanel="can0"), "plant.options.chanel: unknown option; the options are interface, channel"),
    (options(port="x"), "plant.options.port: Expected `int | null`, got `str`"),
    (options(counts_per_rad="[1, 2, 3]"), "plant.options.counts_per_rad: expected 1 or 2 values"),
    (options(node_ids="[1, 1]"), "plant.options.node_ids: expected 2 distinct node ids in 1…127, got [1, 1]"),
    (options(rated_torque=-1), "plant.options.rated_torque: must be positive"),
    (options(sync_timeout=0), "plant.options.sync_timeout: must be positive"),
])
def test_a_bad_option_is_one_error_naming_it(sets: list[str], message: str) -> None:
    with pytest.raises(ScenarioError) as caught:
        settings_of(load_scenario("paper-2link", sets), 2)
    assert str(caught.value).startswith(message)


def test_the_options_default_to_one_node_per_joint_and_a_20_bit_encoder() -> None:
    settings = settings_of(load_scenario("paper-2link", options(velocity_per_rad_s="[1000, 2000]")), 2)
    assert settings.node_ids == [1, 2] and settings.rated_torque is None
    np.testing.assert_allclose(settings.counts_per_rad, 2**20 / (2 * np.pi))
    np.testing.assert_array_equal(settings.velocity_per_rad_s, [1000, 2000])


def test_torques_become_per_mille_of_the_rated_torque_rounded_and_within_int16() -> None:
    rated = default_rated_torque(np.array([50.0, 12.0]))
    np.testing.assert_array_equal(rated, [1.526, 0.367])  # whole mN·m, as 0x6076 holds it
    assert to_per_mille(np.array([50.0, 12.0]), rated) == [32765, 32698]  # the limit fits in INT16
    assert to_per_mille(np.array([0.0007, -0.0008]), np.array([1.0, 1.0])) == [1, -1]
    assert to_per_mille(np.array([1e3, -1e3]), rated) == [32767, -32768]
    assert from_per_mille(-500, 1.526) == pytest.approx(-0.763)
    assert unfit_rated(rated, np.array([50.0, 12.0])) == [] and unfit_rated(rated, np.array([50.1, 12.0])) == [0]


def test_positions_and_velocities_travel_as_int32_increments() -> None:
    per_rad = 2**20 / (2 * np.pi)
    counts = [to_increments(q, per_rad) for q in (0.1, -3.0)]
    np.testing.assert_allclose(from_increments(counts, per_rad), [0.1, -3.0], atol=0.5 / per_rad)
    assert to_increments(1e6, per_rad) == 2**31 - 1 and to_increments(-1e6, per_rad) == -(2**31)


def test_the_power_state_machine_takes_each_of_canopens_transitions_to_where_canopen_expects() -> None:
    """Every commanded transition in BaseNode402's table, fed to the servo side, lands where the
    master side expects it (the automatic ones, of states a servo passes on its own, aside)."""
    commanded = {pair: cw for pair, cw in State402.TRANSITIONTABLE.items()
                 if pair[0] not in ("START", "NOT READY TO SWITCH ON", "FAULT REACTION ACTIVE")}
    assert len(commanded) == 13
    for (before, after), controlword in commanded.items():
        assert next_state(before, controlword, previous=0) == after, (before, hex(controlword))


@pytest.mark.parametrize(("state", "controlword", "previous", "after"), [
    (FAULT, 0x80, 0x80, FAULT),  # a fault reset is the rising edge of bit 7, not the bit
    (FAULT, 0x0F, 0x00, FAULT),  # nothing but a reset leaves FAULT
    (READY, 0x0F, 0x06, ENABLED),  # switch on and enable operation at once: 3 + 4
    (SWITCHED_ON, 0x02, 0x07, SWITCH_ON_DISABLED),  # quick stop of a servo not enabled: 10
    (QUICK_STOP, 0x02, 0x02, QUICK_STOP),  # held while quick stop is commanded
    (QUICK_STOP, 0x06, 0x02, QUICK_STOP),  # shutdown is no transition from QUICK STOP ACTIVE
    (ENABLED, 0x8F, 0x0F, ENABLED),  # bit 7 outside FAULT: no command
])
def test_the_power_state_machine_by_its_edges(state: str, controlword: int, previous: int, after: str) -> None:
    assert next_state(state, controlword, previous) == after


def test_a_statusword_reads_back_as_its_state_and_commands_decode_by_their_bits() -> None:
    for state in (FAULT, SWITCH_ON_DISABLED, READY, SWITCHED_ON, ENABLED, QUICK_STOP):
        mask, bits = State402.SW_MASK[state]
        assert statusword(state) & mask == bits
        assert [s for s, (m, b) in State402.SW_MASK.items() if statusword(state) & m == b] == [state]
    assert [command_of(cw, 0) for cw in (0x00, 0x02, 0x06, 0x07, 0x0F, 0x80)] == [
        "disable voltage", "quick stop", "shutdown", "switch on", "enable operation", "fault reset"]


def test_a_run_stops_on_a_fault_or_a_servo_that_does_not_enable_and_not_on_a_safe_stop() -> None:
    enable, quick_stop = State402.CW_OPERATION_ENABLED, State402.CW_QUICK_STOP
    assert trouble(FAULT, enable, 1, 10) == "in FAULT"
    assert trouble(SWITCHED_ON, enable, 10, 10) is None  # a real servo's brake takes its time
    assert trouble(SWITCHED_ON, enable, 11, 10) == ("in SWITCHED ON, not OPERATION ENABLED, 11 cycles after "
                                                    "enable operation")
    assert trouble(SWITCH_ON_DISABLED, quick_stop, 100, 10) is None  # a quick stop that ends switched off
    assert trouble(SWITCHED_ON, None, 100, 10) is None  # enabled, before the first torque


def test_the_emulated_arm_moves_only_with_every_servo_on() -> None:
    assert motion([ENABLED, ENABLED], [10, 10]) == "torque"
    assert motion([ENABLED, QUICK_STOP], [10, 10]) == "hold"
    assert motion([ENABLED, SWITCHED_ON], [10, 10]) == "brake"
    assert motion([ENABLED, ENABLED], [10, 0]) == "brake"


def test_each_cyclic_pdo_fits_a_classic_can_frame() -> None:
    node = BaseNode402(5, servo_dictionary(5))
    map_pdos(node.rpdo.map, RPDOS)
    map_pdos(node.tpdo.map, TPDOS)
    enabled = {pdo.cob_id: pdo.length for maps in (node.rpdo.map, node.tpdo.map) for pdo in maps.values()
               if pdo.enabled}
    assert enabled == {0x205: 40, 0x185: 56, 0x285: 32}  # bits; the other six PDOs disabled


# --- against emulated servos --------------------------------------------------------------------

class Servos(Process):
    """The emulator process for paper-2link, on a bus of its own."""

    def __init__(self, sets: list[str]) -> None:
        super().__init__("paper-2link", sets)
        assert self.ready.startswith("ready: 2 servos (nodes 1, 2) of two-link"), self.ready

    def pause(self) -> None:
        """SIGSTOP, and wait until each of its threads is stopped: the signal takes effect when it does."""
        self.proc.send_signal(signal.SIGSTOP)
        tasks = Path(f"/proc/{self.proc.pid}/task")
        while any((task / "stat").read_text().rpartition(") ")[2][0] != "T" for task in tasks.iterdir()):
            time.sleep(0.001)


@pytest.mark.processes
def test_the_drive_resets_the_fault_enables_quick_stops_re_arms_and_names_a_silent_node() -> None:
    """Against the emulator process, without Zenoh: the drive's calls as the runtime makes them."""
    with Servos([*RATE]) as servos:
        drive = Cia402Drive(load_scenario("paper-2link", servos.sets))
        try:
            drive.enable()
            assert [node.state for node in drive.nodes] == [SWITCHED_ON] * 2
            np.testing.assert_allclose(drive.rated, [1.526, 1.526])
            first = drive.read()
            np.testing.assert_allclose(first.q, [0.1, 0.0], atol=1e-5)  # the scenario's initial q, braked
            for _ in range(3):
                reading = drive.read()
                drive.write(np.array([1.0, 0.0]))
            assert [node.state for node in drive.nodes] == [ENABLED] * 2
            drive.hold()
            drive.read()
            assert [node.state for node in drive.nodes] == [QUICK_STOP] * 2
            drive.enable()  # a re-arm: nothing to step, the next torque takes the servos on again
            drive.write(np.array([1.0, 0.0]))
            drive.read()
            assert [node.state for node in drive.nodes] == [ENABLED] * 2
            servos.pause()
            try:
                with pytest.raises(TimeoutError, match=r"TxPDO1_node1 \(COB-ID 0x181\), TxPDO2_node1 .* not received "
                                                       r"within 100 ms of the SYNC"):
                    drive.read()
            finally:
                servos.proc.send_signal(signal.SIGCONT)
        finally:
            drive.close()
        said = servos.stop()
    assert reading.dq is not None and np.all(np.isfinite(reading.dq))
    for node in (1, 2):
        for change in ("FAULT -> SWITCH ON DISABLED (fault reset)", "SWITCHED ON -> OPERATION ENABLED",
                       "OPERATION ENABLED -> QUICK STOP ACTIVE", "QUICK STOP ACTIVE -> OPERATION ENABLED",
                       "OPERATION ENABLED -> SWITCH ON DISABLED"):  # the last: close()
            assert f"node {node}: {change}" in said, said


@pytest.mark.processes
def test_a_node_that_does_not_answer_is_named() -> None:
    with Servos([*RATE]) as servos:
        drive = Cia402Drive(load_scenario("paper-2link", [*servos.sets, *options(node_ids="[1, 7]")]))
        try:
            with pytest.raises(ConnectionError, match="node 7 does not answer SDO: is it powered, on this bus"):
                drive.enable()
        finally:
            drive.close()
        servos.stop()


def measured_velocities(mcap: Path) -> dict[int, list[float]]:
    """Each State's dq by its seq, from the MCAP (the trace of a drive without truth has none)."""
    from mcap.reader import make_reader

    with open(mcap, "rb") as f:
        states = (msgspec.json.decode(m.data) for _, _, m in make_reader(f).iter_messages(["/state"]))
        return {state["seq"]: state["dq"] for state in states}


@pytest.mark.processes
@pytest.mark.realtime
def test_a_realtime_run_through_the_cia402_drive_tracks_the_reference(tmp_path: Path) -> None:
    sets = [*RATE, "duration=3", *PATIENT_WATCHDOG]
    with Servos(sets) as servos:
        out = subprocess.run([sys.executable, "-m", "ctm.cli", "run", "paper-2link", "--mode", "realtime",
                              "--drive", "cia402", *sets_of(servos.sets),
                              "--out", str(tmp_path), "--json"], capture_output=True, text=True, timeout=180)
        said = servos.stop()
    result = json.loads(out.stdout)
    # Ran to its end: `ok`, or `degraded` (exit 3) where a loaded machine missed more than 1 %.
    assert result["outcome"] in ("ok", "degraded") and out.returncode == (0 if result["outcome"] == "ok" else 3)
    log = read_log(Path(result["mcap"]))
    assert log.complete and log.counts["truth"] == 0 and log.trace.ticks >= 0.95 * 750  # realtime may drop a few
    assert [e["kind"] for e in log.events if e["source"] == "plant"] == ["start", "end"]
    assert said.count("(fault reset)") == 2 and said.count("SWITCHED ON -> OPERATION ENABLED") == 2
    # The pinocchio drive's steady-state error is ~0.02 and 0.03 rad here; a loaded machine misses more.
    assert max(result["steady_state_error"]) < 0.1, result
    measured = measured_velocities(Path(result["mcap"]))
    dq = np.array([measured[seq] for seq in log.trace.seq])
    moving = np.gradient(log.trace.q, log.trace.t, axis=0)
    assert np.median(np.abs(dq - moving)) < 0.05  # the servos measure velocity


@pytest.mark.processes
@pytest.mark.realtime
def test_a_hung_controller_makes_the_drive_quick_stop_and_the_servos_hold(tmp_path: Path) -> None:
    sets = [*RATE, "duration=4", "clock.mode=realtime", "plant.drive=cia402", *PATIENT_WATCHDOG]
    with Servos(sets) as servos:
        scenario = load_scenario("paper-2link", servos.sets)
        with started_run(tmp_path, "cia402-hung", scenario, 500) as (services, mcap):
            stop_controller_for(services, 0.5)
            assert_all_end_cleanly(services)
        said = servos.stop()
    log = read_log(mcap)
    trip = next(e for e in log.events if e["kind"] == "watchdog")
    assert "without a valid torque" in trip["detail"]
    for node in (1, 2):
        assert f"node {node}: OPERATION ENABLED -> QUICK STOP ACTIVE" in said
    trace = log.trace
    after = trace.seq > trip["seq"] + 2  # the quick stop takes effect at the SYNC after hold()
    assert trace.safe[trace.seq > trip["seq"]].all() and after.sum() > 100
    held = trace.q[after]
    assert np.abs(held - held[0]).max() < 0.05  # the servos hold where the quick stop began
