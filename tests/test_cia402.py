"""The CiA 402 drive: its pure parts, then against emulated servos in a process of their own on a
python-can udp_multicast bus (a random group and port per test), with canopen at both ends and,
for whole runs, the three services over Zenoh and the MCAP read back.

Runs here tick at 250 Hz: 1 kHz through python-can's udp_multicast is beyond a loaded 2-core
machine (benchmarks/cia402.py measures what it sustains)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from canopen import LocalNode
from canopen.profiles.p402 import BaseNode402, State402

from ctm.common.drive import Drive, Reading
from ctm.common.loop import PlantSide
from ctm.common.scenario import ScenarioError, load_scenario
from ctm.runtime.log import read_log
from ctm.services.cia402.dictionary import (ABORT_CONNECTION, CONTROLWORD, CST, ERROR_CODE, MODES_OF_OPERATION, RPDOS,
                                            TPDOS, map_pdos, servo_dictionary)
from ctm.services.cia402.drive import Cia402Drive, torque_cap, trouble, unfit_rated
from ctm.services.cia402.emulator import HEARTBEAT_LOST, Behaviour, Fault, Process, Servo
from ctm.services.cia402.power import (ENABLED, FAULT, QUICK_STOP, READY, SWITCH_ON_DISABLED, SWITCHED_ON, command_of,
                                   next_state, statusword)
from ctm.services.cia402.settings import default_rated_torque, settings_of, to_per_mille
from loaded import LOADED, RATE_HZ, sets as set_args
from test_services import PATIENT_WATCHDOG, assert_all_end_cleanly, started_run, stop_controller_for

RATE = (f"clock.rate={RATE_HZ:g}",)


def options(**values: object) -> list[str]:
    return [f"plant.options.{key}={value}" for key, value in values.items()]


# A whole run whose subject is not the bus's timing waits as a loaded 2-core machine needs: past
# plant.options.sync_timeout's 50 ms for a TPDO, past the servos' 100 ms heartbeat consumer time.
# On CI the mid-run-fault run ended before its fault (the stop found node 2 in QUICK STOP ACTIVE),
# for a reason the test did not print; it now does.
PATIENT_SERVOS = options(sync_timeout=0.5, master_heartbeat=1.0)
PATIENT_BUS = (*LOADED, *PATIENT_SERVOS)


# --- the pure parts ---------------------------------------------------------------------------

@pytest.mark.parametrize(("sets", "message"), [
    (options(chanel="can0"), "plant.options.chanel: unknown option; the options are interface, channel"),
    (options(port="x"), "plant.options.port: Expected `int | null`, got `str`"),
    (options(gear_ratio="[1, 2, 3]"), "plant.options.gear_ratio: expected 1 or 2 values"),
    (options(polarity="[1, 0]"), "plant.options.polarity: 1 or -1 per joint, got [1.0, 0.0]"),
    (options(velocity_unit="rpms"), "plant.options.velocity_unit: Invalid enum value 'rpms': one of 'increments/s', 'rpm', '0.1 rpm'"),
    (options(sync_timeout=0.1, sync_watchdog=0.03), "plant.options.sync_timeout: 0.1 s is not below the servos' SYNC"),
    (options(node_ids="[1, 1]"), "plant.options.node_ids: expected 2 distinct node ids in 1…127, got [1, 1]"),
    (options(rated_torque=-1), "plant.options.rated_torque: must be positive"),
    (options(sync_timeout=0), "plant.options.sync_timeout: must be positive"),
])
def test_a_bad_option_is_one_error_naming_it(sets: list[str], message: str) -> None:
    with pytest.raises(ScenarioError) as caught:
        settings_of(load_scenario("paper-2link", sets), 2)
    assert str(caught.value).startswith(message)


def test_the_options_default_to_one_node_per_joint_and_a_20_bit_encoder() -> None:
    settings = settings_of(load_scenario("paper-2link"), 2)
    assert settings.node_ids == [1, 2] and settings.rated_torque is None
    np.testing.assert_allclose(settings.scaling.counts_per_rad, 2**20 / (2 * np.pi))
    np.testing.assert_allclose(settings.scaling.velocity_per_rad_s, 2**20 / (2 * np.pi))


GEARED = options(gear_ratio=10, increments_per_revolution=2**17, velocity_unit='"0.1 rpm"')


def test_a_geared_joint_in_vendor_units_converts_through_the_gear_polarity_and_offset() -> None:
    scaling = settings_of(load_scenario("paper-2link", [*GEARED, *options(polarity="[1, -1]",
                                                                          position_offset="[0, 0.5]")]), 2).scaling
    # One joint revolution is ten motor revolutions of 2¹⁷ increments; 1 rad/s of the joint is 10/2π rev/s of the motor.
    assert scaling.increments(np.array([2 * np.pi, 0.5])) == [10 * 2**17, 0]
    np.testing.assert_allclose(scaling.q([2**17, -2**17]), [2 * np.pi / 10, 0.5 + 2 * np.pi / 10])
    assert scaling.velocity_units(np.array([1.0, -1.0])) == [round(6000 / (2 * np.pi))] * 2
    np.testing.assert_allclose(scaling.dq([955, 955]), [955 / 954.93, -955 / 954.93], rtol=1e-4)
    rated = np.array([0.5, 0.5])  # the motor's: 5 N·m at the joint
    assert scaling.per_mille(np.array([5.0, 5.0]), rated) == [1000, -1000]
    np.testing.assert_allclose(scaling.torque([500, 500], rated), [2.5, -2.5])


def test_torques_become_per_mille_of_the_rated_torque_rounded_and_within_int16() -> None:
    rated = default_rated_torque(np.array([50.0, 12.0]))
    np.testing.assert_array_equal(rated, [1.526, 0.367])  # whole mN·m, as 0x6076 holds it
    np.testing.assert_array_equal(default_rated_torque(np.array([50.0]), 10.0), [0.153])  # the motor's, behind a gear
    assert to_per_mille(np.array([50.0, 12.0]), rated) == [32765, 32698]  # the limit fits in INT16
    assert to_per_mille(np.array([0.0007, -0.0008]), np.array([1.0, 1.0])) == [1, -1]
    assert to_per_mille(np.array([1e3, -1e3]), rated) == [32767, -32768]
    assert unfit_rated(rated, np.array([50.0, 12.0])) == [] and unfit_rated(rated, np.array([50.1, 12.0])) == [0]
    np.testing.assert_allclose(torque_cap(np.array([0.153]), np.array([3000.0]), np.array([10.0])), [4.59])


def test_positions_and_velocities_travel_as_int32_increments() -> None:
    scaling = settings_of(load_scenario("paper-2link"), 2).scaling
    counts = scaling.increments(np.array([0.1, -3.0]))
    np.testing.assert_allclose(scaling.q(counts), [0.1, -3.0], atol=0.5 / scaling.counts_per_rad[0])
    assert scaling.increments(np.array([1e6, -1e6])) == [2**31 - 1, -(2**31)]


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
    assert trouble(QUICK_STOP, enable, 11, 10).endswith("(by itself: its 0x6007 reaction to the master's heartbeat "
                                                         "lost?)")
    assert trouble(SWITCH_ON_DISABLED, quick_stop, 100, 10) is None  # a quick stop that ends switched off
    assert trouble(SWITCHED_ON, None, 100, 10) is None  # enabled, before the first torque


def servo(**behaviour: object) -> Servo:
    """An emulated servo on no bus: 4 ms per SYNC."""
    return Servo(LocalNode(1, servo_dictionary(1)), 1.0, 4000, Behaviour(**behaviour))


def sync(servo: Servo, controlword: int, speed: float = 0.0) -> tuple[str, str]:
    """One SYNC with `controlword` in force and the joint turning at `speed`: the state it reports, and its motion."""
    servo.node.sdo[MODES_OF_OPERATION].raw = CST
    servo.node.sdo[CONTROLWORD].raw = controlword
    servo.take_in()
    servo.speed = speed
    seen = servo.state, servo.motion  # what its TPDO of this SYNC says, and what the arm does until the next
    servo.tick()
    return seen


def test_the_emulated_brake_opens_before_operation_enabled_and_closes_before_the_torque_goes_off() -> None:
    brake = servo(brake_open_s=0.012, brake_close_s=0.008)  # 3 and 2 SYNCs
    assert [sync(brake, cw)[0] for cw in (0x06, 0x07)] == [READY, SWITCHED_ON]
    assert [sync(brake, 0x0F) for _ in range(4)] == [(SWITCHED_ON, "brake")] * 3 + [(ENABLED, "torque")]
    # Disable operation (0x605C = 1): the servo holds until the joint is at rest and the brake closed.
    assert [sync(brake, 0x07, speed) for speed in (0.5, 0.05, 0.0)] == [(ENABLED, "hold")] * 3
    assert sync(brake, 0x07) == (SWITCHED_ON, "brake")
    # Disable voltage from OPERATION ENABLED: the torque goes off at once, the joint free until the brake holds.
    while brake.state != ENABLED:
        sync(brake, 0x0F)
    assert [sync(brake, 0x00, 0.5) for _ in range(3)] == [(SWITCH_ON_DISABLED, "free")] * 2 + [
        (SWITCH_ON_DISABLED, "brake")]


def test_the_emulated_servo_faults_on_demand_and_stays_stopped_after_the_masters_loss() -> None:
    assert servo(faults=[Fault(1, "power-on")]).state == FAULT
    lost = servo()
    for cw in (0x06, 0x07, 0x0F):
        sync(lost, cw)
    lost.lost_master()  # 0x6007 = 1 by default: a fault
    assert lost.state == FAULT and lost.value(ERROR_CODE) == HEARTBEAT_LOST
    held = servo()
    held.node.sdo[ABORT_CONNECTION].raw = 3  # quick stop
    for cw in (0x06, 0x07, 0x0F):
        sync(held, cw)
    held.lost_master()
    assert sync(held, 0x0F) == (QUICK_STOP, "hold")  # not taken on again by the controlword still in force
    assert [sync(held, cw)[0] for cw in (0x02, 0x0F)] == [QUICK_STOP, ENABLED]  # a new command does


class Limiting(Drive):
    """A drive whose servo applies half of what it is given from tick 2 on, and says so."""

    latency = 1

    def __init__(self, scenario) -> None:
        super().__init__(scenario)
        self.joints, self.torque_limit, self.k, self.given = ["a", "b"], np.array([50.0, 50.0]), 0, np.zeros(2)

    def read(self) -> Reading:
        self.k += 1
        return Reading(np.array([0.1, 0.0]), None, self.given / 2 if self.k > 2 else None)

    def write(self, tau: np.ndarray) -> None:
        self.given = tau

    def hold(self) -> None:
        return None


def test_a_torque_the_drive_measured_as_applied_is_what_the_state_reports() -> None:
    plant = PlantSide(load_scenario("paper-2link"), Limiting(load_scenario("paper-2link")))
    states = []
    for _ in range(4):
        plant.sample()
        states.append(plant.state())
        plant.apply(None)
    assert [s.applied_as for s in states] == ["initial", "initial", "clamped", "clamped"]
    gravity = np.array(states[0].applied)
    np.testing.assert_allclose(states[2].applied, gravity / 2)  # what the servo said, not the gateway's torque


def test_each_cyclic_pdo_fits_a_classic_can_frame() -> None:
    node = BaseNode402(5, servo_dictionary(5))
    map_pdos(node.rpdo.map, RPDOS)
    map_pdos(node.tpdo.map, TPDOS)
    enabled = {pdo.cob_id: pdo.length for maps in (node.rpdo.map, node.tpdo.map) for pdo in maps.values()
               if pdo.enabled}
    assert enabled == {0x205: 40, 0x185: 56, 0x285: 48}  # bits; the other six PDOs disabled


# --- against emulated servos --------------------------------------------------------------------

class Servos(Process):
    """The emulator process for paper-2link, on a bus of its own."""

    def __init__(self, sets: list[str], args: tuple[str, ...] = ()) -> None:
        super().__init__("paper-2link", sets, args)
        assert self.ready.startswith("ready: 2 servos (nodes 1, 2) of two-link"), self.ready

    def pause(self) -> None:
        """SIGSTOP, and wait until each of its threads is stopped: the signal takes effect when it does."""
        self.proc.send_signal(signal.SIGSTOP)
        tasks = Path(f"/proc/{self.proc.pid}/task")
        while any((task / "stat").read_text().rpartition(") ")[2][0] != "T" for task in tasks.iterdir()):
            time.sleep(0.001)


BRAKE = ("--brake-ms", "40")


@pytest.mark.processes
@pytest.mark.realtime
def test_a_power_on_fault_is_refused_or_reset_by_option_and_the_drive_enables_quick_stops_re_arms() -> None:
    """Against the emulator process, without Zenoh: the drive's calls as the runtime makes them."""
    with Servos([*RATE], ("--fault", "1:power-on", *BRAKE)) as servos:
        refusing = Cia402Drive(load_scenario("paper-2link", servos.sets))
        try:
            with pytest.raises(RuntimeError, match=r"at power-on node 1 in FAULT \(error code 0x603F = 0x3220\): "
                                                   "find its cause, or set plant.options.fault_reset = true"):
                refusing.enable()
        finally:
            refusing.close()
        drive = Cia402Drive(load_scenario("paper-2link", [*servos.sets, *options(fault_reset="true")]))
        try:
            drive.enable()  # returns once the brakes are open
            assert [node.state for node in drive.nodes] == [ENABLED] * 2
            assert any("node 1 in FAULT (error code 0x603F = 0x3220): reset" in note for note in drive.notes())
            np.testing.assert_allclose(drive.rated, [1.526, 1.526])
            first = drive.read()
            np.testing.assert_allclose(first.q, [0.1, 0.0], atol=0.1)  # held by the nominal gravity, not braked
            for _ in range(3):
                reading = drive.read()
                drive.write(np.array([1.0, 0.0]))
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
                                                       r"within 50 ms of the SYNC"):
                    drive.read()
            finally:
                servos.proc.send_signal(signal.SIGCONT)
            drive.stop()
        finally:
            drive.close()
        said = servos.stop()
    assert reading.dq is not None and np.all(np.isfinite(reading.dq))
    assert said.count("(fault reset)") == 1  # node 1's, once the option said so; never at the end
    for node in (1, 2):
        for change in ("SWITCHED ON -> OPERATION ENABLED", "OPERATION ENABLED -> QUICK STOP ACTIVE",
                       "QUICK STOP ACTIVE -> OPERATION ENABLED", "OPERATION ENABLED -> SWITCHED ON (brake closed)",
                       "SWITCHED ON -> SWITCH ON DISABLED"):  # the last two: the stop
            assert f"node {node}: {change}" in said, said


@pytest.mark.processes
def test_a_node_that_does_not_answer_and_an_sdo_abort_are_named() -> None:
    with Servos([*RATE]) as servos:
        drive = Cia402Drive(load_scenario("paper-2link", [*servos.sets, *options(node_ids="[1, 7]")]))
        try:
            with pytest.raises(ConnectionError, match="node 7 does not answer SDO: is it powered, on this bus"):
                drive.enable()
        finally:
            drive.close()
        drive = Cia402Drive(load_scenario("paper-2link", [*servos.sets, "clock.rate=200"]))
        try:
            with pytest.raises(ConnectionError, match=r"node 1: SDO write of 0x1006:00 = 5000 failed: Code 0x06090030"):
                drive.enable()
        finally:
            drive.close()
        servos.stop()


@pytest.mark.processes
@pytest.mark.realtime
def test_the_masters_loss_is_supervised_by_the_servos_and_a_reboot_is_named() -> None:
    """The drive stops sending (SYNC and heartbeat): the servos' heartbeat consumer quick-stops them
    (0x6007 = 3) before their SYNC watchdog faults them; a node that reboots is named by its boot-up."""
    # The TPDOs' wait is not what this is about: widened (below the 400 ms watchdog), so that on a busy
    # machine the boot-up, not a late TPDO, is what the rebooting node's SYNC meets.
    with Servos([*RATE], ("--sync-watchdog-ms", "400", "--reboot", "1:30")) as servos:
        drive = Cia402Drive(load_scenario("paper-2link", [*servos.sets, *options(master_heartbeat=0.15,
                                                                                sync_timeout=0.3)]))
        try:
            drive.enable()
            with pytest.raises(RuntimeError, match="node 1 sent a boot-up message mid-run: it rebooted"):
                for _ in range(60):
                    drive.write(drive.robot.gravity(drive.read().q))
        finally:
            drive.close()
        drive = Cia402Drive(load_scenario("paper-2link", [*servos.sets, *options(master_heartbeat=0.15,
                                                                                sync_timeout=0.3, start_tolerance=1)]))
        try:
            drive.enable()
            drive.heartbeat.stop()  # the master frozen: neither heartbeat nor SYNC
            time.sleep(1.0)
        finally:
            drive.close()
        said = servos.stop()
    assert "node 1: reboots" in said
    assert "node 2: OPERATION ENABLED -> SWITCHED ON (brake closed)" in said, said  # stopped while node 1 was silent
    for node in (1, 2):
        assert f"node {node}: OPERATION ENABLED -> QUICK STOP ACTIVE (the master's heartbeat lost)" in said, said


def runs(tmp_path: Path, sets: list[str], drive: str = "cia402") -> tuple[dict, subprocess.CompletedProcess]:
    out = subprocess.run([sys.executable, "-m", "ctm.cli", "run", "paper-2link", "--mode", "realtime",
                          "--drive", drive, *set_args(*sets), "--out", str(tmp_path), "--json"],
                         capture_output=True, text=True, timeout=180)
    return (json.loads(out.stdout) if out.stdout else {}), out


@pytest.mark.processes
@pytest.mark.realtime
def test_a_geared_servo_in_vendor_units_tracks_as_the_simulator_and_wrong_units_are_refused(tmp_path: Path) -> None:
    sets = [*LOADED, "duration=3"]
    baseline, _ = runs(tmp_path, sets, "pinocchio")
    with Servos([*sets, *PATIENT_SERVOS, *GEARED], BRAKE) as servos:
        # First, while the arm is where the scenario starts: the run stops it at its end pose.
        wrong, refused = runs(tmp_path, [*servos.sets, *options(increments_per_revolution=2**20)])
        geared, out = runs(tmp_path, servos.sets)
        said = servos.stop()
    assert geared["outcome"] in ("ok", "degraded"), (geared.get("reason"), out.stderr)
    ratio = np.array(geared["rms_tracking_error"]) / np.array(baseline["rms_tracking_error"])
    assert np.all((0.9 < ratio) & (ratio < 1.1)), (geared["rms_tracking_error"], baseline["rms_tracking_error"])
    # Refused before tick 0: the plant exits 2 with one line; the recorder finalises a log without a
    # tick, whose outcome is `aborted` with the plant's reason (exit 3).
    assert refused.returncode == 3 and "plant exited with 2" in refused.stderr, refused.stderr
    assert wrong["outcome"] == "aborted" and wrong["steps"] == 0 and "0x6064 = 20861 increments" in wrong["reason"]
    said_by_plant = "".join(refused.stderr.split())  # the console wraps long lines, wherever
    assert "".join(("joint joint1 (node 1): 0x6064 = 20861 increments reads q = 0.0125 rad, the scenario starts at "
                    "initial.q = 0.1 rad").split()) in said_by_plant, refused.stderr
    assert said.count("SWITCHED ON -> OPERATION ENABLED") == 2  # the geared run's; never in the refused one


SPEED = re.compile(r"node (\d): (.+?) -> (.+?) at (-?[\d.]+) rad/s")


def torque_off_speeds(said: str, nodes: tuple[int, ...] = (1, 2)) -> list[float]:
    """How fast the joints of `nodes` turned where the emulator took their torque off before a brake held."""
    return [abs(float(match[4])) for match in SPEED.finditer(said) if int(match[1]) in nodes]


@pytest.mark.processes
@pytest.mark.realtime
@pytest.mark.parametrize(("fault", "where"), [
    ("2:stop", "at the stop: node 2 in FAULT (error code 0x603F = 0x2310)"),
    ("2:250", "node 2 in FAULT (error code 0x603F = 0x2310)"),
])
def test_a_fault_at_the_end_or_mid_run_aborts_the_run_naming_it_and_the_healthy_servo_stops_under_sync(
        tmp_path: Path, fault: str, where: str) -> None:
    sets = [*PATIENT_BUS, "duration=2"]
    with Servos(sets, (*BRAKE, "--fault", fault)) as servos:
        result, out = runs(tmp_path, servos.sets)
        said = servos.stop()
    assert result["outcome"] == "aborted" and where in result["reason"], (result.get("reason"), out.stderr)
    events = [e for e in read_log(Path(result["mcap"])).events if e["source"] == "plant"]
    assert events[-1]["kind"] == "aborted" and where in events[-1]["detail"]
    stop = next(e["detail"] for e in events if e["kind"] == "drive" and e["detail"].startswith("the stop"))
    healthy = "OPERATION ENABLED" if fault.endswith("stop") else "QUICK STOP ACTIVE"  # the runtime's hold() first
    faulted = "OPERATION ENABLED -> FAULT" if fault.endswith("stop") else "FAULT -> FAULT"
    assert f"node 1 {healthy} -> SWITCH ON DISABLED; node 2 {faulted}" in stop, (stop, result["reason"])
    # The healthy servo: its own stop (disable operation, brake closed) at the end; after the other's
    # fault mid-run the runtime's quick stop, then switched off once at rest, both under SYNC.
    stopped = (("OPERATION ENABLED -> SWITCHED ON (brake closed)", "SWITCHED ON -> SWITCH ON DISABLED")
               if fault.endswith("stop") else
               ("OPERATION ENABLED -> QUICK STOP ACTIVE", "QUICK STOP ACTIVE -> SWITCH ON DISABLED"))
    assert all(f"node 1: {change}" in said for change in stopped), said
    assert max(torque_off_speeds(said, (1,)), default=0.0) < 0.1, said
    assert "(fault reset)" not in said and "node 2: FAULT ->" not in said  # never reset, left for its operator


@pytest.mark.processes
@pytest.mark.realtime
@pytest.mark.parametrize("end", ["frozen", "sigterm"])
def test_a_frozen_or_stopped_plant_leaves_the_servos_stopped_never_on_their_last_torque(
        tmp_path: Path, end: str) -> None:
    """Frozen (SIGSTOP, 0.6 s: no SYNC, no heartbeat): the servos' heartbeat consumer quick-stops them
    and the run, resumed, aborts naming it. SIGTERM: the plant's own stop, under SYNC, then off at rest."""
    sets = [*RATE, "duration=6", "clock.mode=realtime", "plant.drive=cia402", *PATIENT_WATCHDOG]
    with Servos(sets, BRAKE) as servos:
        scenario = load_scenario("paper-2link", servos.sets)
        with started_run(tmp_path, f"cia402-{end}", scenario, 250) as (services, mcap):
            plant = services.procs["plant"]
            if end == "frozen":
                plant.send_signal(signal.SIGSTOP)
                time.sleep(0.6)
                plant.send_signal(signal.SIGCONT)
            else:
                plant.send_signal(signal.SIGTERM)
            assert plant.wait(timeout=60) != 0
            for name in ("controller", "recorder"):
                services.procs[name].wait(timeout=60)
        said = servos.stop()
    closing = [e for e in read_log(mcap).events if e["source"] == "plant"][-1]
    assert closing["kind"] == "aborted", closing
    if end == "frozen":  # resumed, it finds them quick-stopped, or (loaded) their TPDOs late after the freeze
        assert ("QUICK STOP ACTIVE" in closing["detail"] and "heartbeat" in closing["detail"]
                or "not received within" in closing["detail"]), closing
        for node in (1, 2):
            assert f"node {node}: OPERATION ENABLED -> QUICK STOP ACTIVE (the master's heartbeat lost)" in said, said
    else:
        assert "stopped by a signal" in closing["detail"], closing
    for node in (1, 2):
        assert f"node {node}: QUICK STOP ACTIVE -> SWITCH ON DISABLED" in said or \
            f"node {node}: SWITCHED ON -> SWITCH ON DISABLED" in said, said
    assert max(torque_off_speeds(said), default=0.0) < 0.1, said


@pytest.mark.processes
@pytest.mark.realtime
def test_a_servo_that_delivers_less_than_the_limit_caps_it_and_says_so(tmp_path: Path) -> None:
    sets = [*PATIENT_BUS, "duration=2"]
    with Servos(sets, ("--max-torque", "300")) as servos:
        result, out = runs(tmp_path, servos.sets)
        servos.stop()
    log = read_log(Path(result["mcap"]))
    said = [e["detail"] for e in log.events if e["kind"] == "drive"]
    assert any("0x6072 = 300 ‰ × 0x6076 = 1.526 N·m × gear 1 = 0.4578 N·m, below its torque limit 50 N·m: the "
               "limit is capped there" in detail for detail in said), (said, out.stderr)
    applied = [state["applied"] for state in states_of(Path(result["mcap"])) if state["applied"]]
    assert np.abs(np.array(applied)).max() <= 0.4578 + 1e-9


def states_of(mcap: Path) -> list[dict]:
    """The States of the MCAP, as dicts (the trace of a drive without truth has not all of their fields)."""
    from mcap.reader import make_reader

    with open(mcap, "rb") as f:
        return [msgspec.json.decode(m.data) for _, _, m in make_reader(f).iter_messages(["/state"])]


@pytest.mark.processes
@pytest.mark.realtime
def test_a_realtime_run_through_the_cia402_drive_tracks_the_reference(tmp_path: Path) -> None:
    sets = [*PATIENT_BUS, "duration=3"]
    with Servos(sets, BRAKE) as servos:
        result, out = runs(tmp_path, servos.sets)
        said = servos.stop()
    # Ran to its end: `ok`, or `degraded` (exit 3) where a loaded machine missed more than 1 %.
    assert result["outcome"] in ("ok", "degraded") and out.returncode == (0 if result["outcome"] == "ok" else 3)
    log = read_log(Path(result["mcap"]))
    assert log.complete and log.counts["truth"] == 0 and log.trace.ticks >= 0.95 * 750  # realtime may drop a few
    assert [e["kind"] for e in log.events if e["source"] == "plant"] == ["start", "drive", "end"]  # drive: the stop
    assert "(fault reset)" not in said and said.count("SWITCHED ON -> OPERATION ENABLED") == 2
    for node in (1, 2):  # the stop at the end: the servo stops and closes its brake before the torque goes off
        assert f"node {node}: OPERATION ENABLED -> SWITCHED ON (brake closed)" in said, said
    assert not torque_off_speeds(said)  # no torque went off before a brake held
    stop = [e["detail"] for e in log.events if e["kind"] == "drive"]
    assert len(stop) == 1 and stop[0].endswith("node 1 OPERATION ENABLED -> SWITCH ON DISABLED; node 2 OPERATION "
                                                "ENABLED -> SWITCH ON DISABLED"), stop  # the log says so too
    # The pinocchio drive's steady-state error is ~0.02 and 0.03 rad here; a loaded machine misses more.
    assert max(result["steady_state_error"]) < 0.1, result
    measured = {state["seq"]: state["dq"] for state in states_of(Path(result["mcap"]))}
    dq = np.array([measured[seq] for seq in log.trace.seq])
    moving = np.gradient(log.trace.q, log.trace.t, axis=0)
    assert np.median(np.abs(dq - moving)) < 0.05  # the servos measure velocity


@pytest.mark.processes
@pytest.mark.realtime
def test_a_hung_controller_makes_the_drive_quick_stop_and_the_servos_hold(tmp_path: Path) -> None:
    sets = [*RATE, "duration=4", "clock.mode=realtime", "plant.drive=cia402", *PATIENT_WATCHDOG,
            *PATIENT_SERVOS]  # the gateway's watchdog is the subject, not the bus's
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
        assert f"node {node}: QUICK STOP ACTIVE -> SWITCH ON DISABLED" in said  # the end: off once at rest
    assert torque_off_speeds(said) and max(torque_off_speeds(said)) < 0.1, said
    trace = log.trace
    after = trace.seq > trip["seq"] + 2  # the quick stop takes effect at the SYNC after hold()
    assert trace.safe[trace.seq > trip["seq"]].all() and after.sum() > 100
    held = trace.q[after]
    assert np.abs(held - held[0]).max() < 0.05  # the servos hold where the quick stop began
