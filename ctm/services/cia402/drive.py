"""The CiA 402 drive: CANopen servos in cyclic synchronous torque (mode 10), over python-can.

Every tick, read() sends one SYNC and waits for every node's TPDOs of that cycle (statusword,
position, mode display; velocity, torque actual); write() sends each node's RPDO (controlword,
target torque, mode), which the servo takes in at the next SYNC: latency 1, as on real servos.
hold() sends the quick stop command instead, and the servo holds by itself. Units are the
servo's (settings.py converts them through the gear, polarity and offset).

enable() the first time configures the nodes by SDO (NMT, PDO mapping, cycle period, heartbeat
consumer, abort connection option; rated and max torque, stop option codes read), each access
named when it fails; then, with SYNC and RPDOs on periodic tasks as canopen's BaseNode402
expects, checks what it measures before anything is enabled (the start pose, the joint limits,
the velocity against the change of position, the servo's torque limit) and refuses the run
naming the joint, object and figures; shows a fault found at power-on and resets it only where
plant.options.fault_reset says so; sets mode 10 and steps each node to OPERATION ENABLED, with
the gravity torque of the measured pose as its target, and returns once every brake is open:
tick 0 starts with the arm held by its motors, as the gateway's first torque says. On a re-arm,
a servo in QUICK STOP ACTIVE resumes with the next torque (transition 16), others step again.

stop() is the controlled stop at every end of a run, normal or not, under SYNC until it is done:
disable operation (where 0x605C = 1: the servo stops, closes its brake, then shows SWITCHED ON)
or quick stop, a wait for each servo's end state or standstill, and only then the torque off;
a fault is never reset there, and every fault found raises, for the closing Event. close() looks
at the statuswords afresh, stops what stop() did not, stops the heartbeat and releases the bus.

Threads: canopen's notifier thread receives (TPDOs, SDO responses, heartbeats) and hands each
cycle's TPDOs over to the tick loop through `Cycle`; everything else runs in the runtime's thread.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from contextlib import contextmanager
from typing import Iterator

import canopen
import numpy as np
from canopen.pdo import PdoMap
from canopen.profiles.p402 import BaseNode402, State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from ctm.common.drive import Drive, Reading
from ctm.common.scenario import Scenario, ScenarioError, per_joint
from ctm.common.setup import robot_of
from ctm.services.cia402.dictionary import (ABORT_CONNECTION, CIA402, CONSUMER_HEARTBEAT, CONTROLWORD, CST, CST_NAME,
                                            CYCLE_PERIOD, DEVICE_TYPE, DISABLE_OPERATION_OPTION, ERROR_CODE,
                                            HEARTBEAT, INTERNAL_LIMIT, MASTER_ID, MAX_TORQUE, POSITION_ACTUAL,
                                            QUICK_STOP_OPTION, RATED_TORQUE, RPDOS, STATUSWORD, SUPPORTED_MODES,
                                            TARGET_TORQUE, TORQUE_ACTUAL, TPDOS, VELOCITY_ACTUAL, filters, map_pdos,
                                            master_hears, servo_dictionary)
from ctm.services.cia402.power import (ENABLED, FAULT, FAULT_REACTION, QUICK_STOP, READY, SWITCH_ON_DISABLED,
                                       SWITCHED_ON)
from ctm.services.cia402.settings import PER_MILLE_MAX, Options, bus_kwargs, new_network, settings_of

ENABLE = State402.CW_OPERATION_ENABLED
QUICK_STOP_COMMAND = State402.CW_QUICK_STOP
DISABLE_OPERATION = State402.CW_SWITCH_ON  # transition 5, with the servo's 0x605C reaction
DISABLE_VOLTAGE = State402.CW_DISABLE_VOLTAGE
FAULTS = (FAULT, FAULT_REACTION)
AT_REST_CYCLES = 3  # consecutive SYNCs below plant.options.standstill: a joint at rest
OPERATIONAL = 0x05  # the NMT state the drive's heartbeat says
# canopen's timeouts (SDO 0.3 s, a state change 0.4 s, a TPDO 0.2 s) suit an idle machine: on a
# loaded one a virtual bus can answer later. A real servo answers in milliseconds either way, so
# the longer ones only make a failure take longer to be reported.
SDO_TIMEOUT_S = 1.0
NODE_TIMEOUTS_S = {"TIMEOUT_SWITCH_OP_MODE": 2.0, "TIMEOUT_SWITCH_STATE_FINAL": 4.0,
                   "TIMEOUT_SWITCH_STATE_SINGLE": 2.0, "TIMEOUT_CHECK_TPDO": 1.0}


class SdoError(ConnectionError):
    """An SDO access that failed, naming node, object, value and abort code (`answered`: the node
    aborted it; else it did not answer)."""

    def __init__(self, message: str, answered: bool) -> None:
        super().__init__(message)
        self.answered = answered


def trouble(state: str, commanded: int | None, waited: int, patience: int) -> str | None:
    """Why a servo in `state` cannot go on, `waited` SYNCs after `commanded` was first sent (None: it can)."""
    if state in FAULTS:
        return f"in {state}"
    if commanded == ENABLE and state != ENABLED and waited > patience:
        why = " (by itself: its 0x6007 reaction to the master's heartbeat lost?)" if state == QUICK_STOP else ""
        return f"in {state}, not {ENABLED}, {waited} cycles after enable operation{why}"
    return None


def unfit_rated(rated: np.ndarray, limit: np.ndarray) -> list[int]:
    """The joints whose limit exceeds what 0x6071 (INT16 ‰ of the joint's rated torque) can express."""
    return np.flatnonzero(limit > rated * PER_MILLE_MAX + 1e-9).tolist()


def torque_cap(rated: np.ndarray, max_per_mille: np.ndarray, gear: np.ndarray) -> np.ndarray:
    """The joint torque the servos deliver at most: 0x6072 × 0x6076 × gear [N·m]."""
    return max_per_mille / 1000 * rated * gear


class Cycle:
    """The TPDOs due after one SYNC, ticked off in canopen's notifier thread as they arrive."""

    def __init__(self, due: list[PdoMap]) -> None:
        self.due = due
        self.pending: set[int] = set()
        self.lock = threading.Lock()
        self.complete = threading.Event()
        for pdo in due:
            pdo.add_callback(self._arrived)  # after BaseNode402's own, which stores the values

    def _arrived(self, pdo: PdoMap) -> None:
        with self.lock:
            self.pending.discard(id(pdo))
            if not self.pending:
                self.complete.set()

    def start(self) -> None:
        """Before the SYNC: from now on, every due TPDO counts for this cycle."""
        with self.lock:
            self.pending = {id(pdo) for pdo in self.due}
            self.complete.clear()

    def wait(self, timeout: float) -> list[PdoMap]:
        """Until every due TPDO is in, or `timeout`: the ones still missing."""
        if self.complete.wait(timeout):
            return []
        with self.lock:
            return [pdo for pdo in self.due if id(pdo) in self.pending]


@contextmanager
def cycling(network: canopen.Network, nodes: list[BaseNode402], period: float) -> Iterator[None]:
    """SYNC and every node's RPDOs sent on python-can's periodic tasks: with synchronous PDOs,
    BaseNode402 sets a controlword by updating the RPDO and waits for the statusword's TPDO."""
    rpdos = [pdo for node in nodes for pdo in node.rpdo.map.values() if pdo.enabled]
    for pdo in rpdos:
        pdo.start(period)
    network.sync.start(period)
    try:
        yield
    finally:
        network.sync.stop()
        for pdo in rpdos:
            pdo.stop()
        time.sleep(2 * period)  # python-can's stop() does not join its thread, which may send once more


def patient(node: BaseNode402) -> BaseNode402:
    """The node with canopen's timeouts stretched (SDO_TIMEOUT_S, NODE_TIMEOUTS_S), and every SDO
    access of it named when it fails (`SdoError`)."""
    node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
    for name, seconds in NODE_TIMEOUTS_S.items():
        setattr(node, name, seconds)
    client = node.sdo
    upload, download = client.upload, client.download

    def named(what: str, call, index: int, subindex: int, data: bytes | None = None):
        try:
            return call(index, subindex) if data is None else call(index, subindex, data)
        except (SdoAbortedError, SdoCommunicationError) as err:  # a message naming neither node nor object
            value = ""
            if data is not None:
                try:
                    value = f" = {node.object_dictionary.get_variable(index, subindex).decode_raw(data)}"
                except Exception:  # an object outside the dictionary: its bytes
                    value = f" = 0x{bytes(data).hex()}"
            raise SdoError(f"node {node.id}: SDO {what} of 0x{index:04X}:{subindex:02X}{value} failed: {err}",
                           isinstance(err, SdoAbortedError)) from None

    client.upload = lambda index, subindex: named("read", upload, index, subindex)
    client.download = lambda index, subindex, data, force_segment=False: named(
        "write", lambda i, s, d: download(i, s, d, force_segment), index, subindex, data)
    return node


def configure(node: BaseNode402, period: float, options: Options) -> dict[str, int]:
    """NMT pre-operational, check it is a CiA 402 device with mode 10, map its PDOs, set its cycle
    period, heartbeat consumer and abort connection option by SDO; returns what it read of it."""
    node.nmt.state = "PRE-OPERATIONAL"
    try:
        device = node.sdo[DEVICE_TYPE].raw
    except SdoError as err:
        if err.answered:
            raise
        raise ConnectionError(f"node {node.id} does not answer SDO: is it powered, on this bus, with this node id?"
                              ) from None
    if device & 0xFFFF != CIA402:
        raise ConnectionError(f"node {node.id} is not a CiA 402 device (device type 0x{device:08X})")
    if not node.sdo[SUPPORTED_MODES].raw & 1 << (CST - 1):
        raise ConnectionError(f"node {node.id}: 0x6502 (supported drive modes) lacks cyclic synchronous torque (10)")
    map_pdos(node.rpdo.map, RPDOS)
    map_pdos(node.tpdo.map, TPDOS)
    node.rpdo.save()
    node.tpdo.save()
    node.sdo[CYCLE_PERIOD].raw = round(period * 1e6)
    if options.master_heartbeat is not None:
        node.sdo[CONSUMER_HEARTBEAT][1].raw = MASTER_ID << 16 | round(options.master_heartbeat * 1000)
    if options.abort_connection is not None:
        node.sdo[ABORT_CONNECTION].raw = options.abort_connection
    return {index: node.sdo[index].raw for index in (RATED_TORQUE, MAX_TORQUE, QUICK_STOP_OPTION,
                                                      DISABLE_OPERATION_OPTION, STATUSWORD, ERROR_CODE)}


class Cia402Drive(Drive):
    """CANopen CiA 402 servos in cyclic synchronous torque over python-can: one SYNC per tick."""

    measures_velocity = True
    latency = 1  # an RPDO takes effect at the next SYNC
    description = __doc__

    def __init__(self, scenario: Scenario) -> None:
        super().__init__(scenario)
        self.robot = robot_of(scenario)
        self.scenario = scenario
        self.settings = settings_of(scenario, self.robot.dof)
        self.scaling = self.settings.scaling
        self.joints = self.robot.joint_names
        self.torque_limit = self.robot.torque_limit  # lowered in place to what the servos deliver, before tick 0
        gateway = scenario.gateway.torque_limit  # what the gateway will let through, to check the scaling against
        self.passed = (self.torque_limit.copy() if gateway is None else
                       np.minimum(self.torque_limit, per_joint(gateway, self.robot.dof, "gateway.torque_limit")))
        self.patience = math.ceil(self.settings.options.enable_timeout / self.period)
        self.network: canopen.Network | None = None
        self.nodes: list[BaseNode402] = []
        self.cycle: Cycle | None = None
        self.heartbeat = None
        self.read_back: list[dict[int, int]] = []  # per node, what configure() read
        self.rated = np.zeros(self.robot.dof)  # the motors' [N·m]
        self.commanded: int | None = None  # the controlword sent every tick since `waited` SYNCs
        self.waited = 0
        self.booted: list[int] = []  # nodes whose boot-up message came after they were configured
        self.stopped = False
        self._notes: list[str] = []

    def notes(self) -> list[str]:
        """What the drive did that the run's log should say (a torque limit capped, a power-on fault reset)."""
        notes, self._notes = self._notes, []
        return notes

    # --- before tick 0 ----------------------------------------------------------------------

    def enable(self) -> None:
        """The first time, configure and check; then take every servo not standing to OPERATION
        ENABLED, holding the arm against gravity (the module's docstring says why and how)."""
        first = self.network is None
        if first:
            self._open()
        behind = [node for node in self.nodes if node.state not in (ENABLED, QUICK_STOP)]
        if first or behind:
            with cycling(self.network, self.nodes, self.period):
                self._fresh()
                if first:
                    self._check_start()
                    self._power_on_faults()
                for node in behind:
                    self._switch_on(node)
                self._enable_operation(behind)
        self.commanded, self.waited, self.stopped = None, 0, False

    def _open(self) -> None:
        ids = self.settings.node_ids
        self.network = new_network()
        self.nodes = [patient(BaseNode402(node_id, servo_dictionary(node_id))) for node_id in ids]
        for node in self.nodes:
            self.network.add_node(node)
        self.network.connect(**bus_kwargs(self.settings.options, filters(master_hears(ids))))
        options = self.settings.options
        self.read_back = [configure(node, self.period, options) for node in self.nodes]
        if abs(self.period * 1e6 - round(self.period * 1e6)) > 1e-3:
            self._notes.append(f"0x1006 = {round(self.period * 1e6)} µs for a tick of {self.period * 1e6:.3f} µs: the "
                               "servos' cycle and the SYNCs drift apart (a rate whose period is whole µs avoids it)")
        self.rated = np.array([found[RATED_TORQUE] / 1000 for found in self.read_back])
        self._check_torque()
        if options.master_heartbeat is not None:  # the servos' 0x1016 watch it, 0x6007 says what they do without
            self.heartbeat = self.network.send_periodic(HEARTBEAT + MASTER_ID, [OPERATIONAL],
                                                        options.master_heartbeat / 3)
        for node in self.nodes:
            node.setup_402_state_machine(read_pdos=False)  # the PDOs as mapped: no SDO upload
            node.nmt.add_heartbeat_callback(lambda state, node_id=node.id: self._heard(node_id, state))
            node.nmt.state = "OPERATIONAL"
        self.cycle = Cycle([pdo for node in self.nodes for pdo in node.tpdo.map.values() if pdo.enabled])

    def _heard(self, node_id: int, state: int) -> None:
        if state == 0:  # a boot-up message: the node reset, its mapping and power state gone
            self.booted.append(node_id)

    def _check_torque(self) -> None:
        """0x6076 against plant.options.rated_torque; 0x6071's range and the servo's 0x6072 against
        the torque limit: the first refuses the run, the second caps the limit and says so."""
        expected, gear = self.settings.rated_torque, self.scaling.gear
        if expected is not None and not np.allclose(self.rated, expected, rtol=0, atol=5e-4):
            wrong = int(np.flatnonzero(~np.isclose(self.rated, expected, rtol=0, atol=5e-4))[0])
            raise ScenarioError(f"joint {self.joints[wrong]} (node {self.nodes[wrong].id}): 0x6076 (motor rated "
                                f"torque) = {self.rated[wrong]:g} N·m, plant.options.rated_torque says "
                                f"{expected[wrong]:g} N·m")
        if unfit := unfit_rated(self.rated * gear, self.passed):
            j = unfit[0]
            raise ScenarioError(f"joint {self.joints[j]} (node {self.nodes[j].id}): its torque limit "
                                f"{self.passed[j]:g} N·m exceeds what 0x6071 expresses (32.767 × 0x6076 = "
                                f"{self.rated[j]:g} N·m × gear {gear[j]:g}): lower gateway.torque_limit")
        most = np.array([found[MAX_TORQUE] for found in self.read_back], dtype=float)
        cap = torque_cap(self.rated, most, gear)
        for j in np.flatnonzero(cap < self.torque_limit - 1e-9).tolist():
            self._notes.append(f"joint {self.joints[j]} (node {self.nodes[j].id}): 0x6072 = {most[j]:g} ‰ × 0x6076 = "
                               f"{self.rated[j]:g} N·m × gear {gear[j]:g} = {cap[j]:.4g} N·m, below its torque "
                               f"limit {self.torque_limit[j]:g} N·m: the limit is capped there")
        # In place: the runtime holds this array from the drive's construction on.
        np.minimum(self.torque_limit, cap, out=self.torque_limit)

    def _fresh(self, nodes: list[BaseNode402] | None = None, strict: bool = True) -> list[BaseNode402]:
        """Wait for the TPDOs of one SYNC of the periodic task from `nodes` (all), whose values then
        are this moment's; returns those that sent none (strict: raises naming them)."""
        timeout = NODE_TIMEOUTS_S["TIMEOUT_CHECK_TPDO"]
        silent = [node for node in self.nodes if nodes is None or node in nodes
                  if any(pdo.enabled and pdo.wait_for_reception(timeout) is None for pdo in node.tpdo.map.values())]
        if silent and strict:
            raise TimeoutError(", ".join(f"node {node.id}" for node in silent) + f": no TPDOs within {timeout:g} s of "
                               "SYNCs")
        return silent

    def _measured(self) -> tuple[list[int], list[int], np.ndarray, np.ndarray]:
        increments, units = self._actual(POSITION_ACTUAL), self._actual(VELOCITY_ACTUAL)
        return increments, units, self.scaling.q(increments), self.scaling.dq(units)

    def _check_start(self) -> None:
        """Before any servo is enabled: the measured pose against the scenario's start and the joint
        limits, and the velocity against the change of position over a few SYNCs; a ScenarioError
        naming the joint, the object and the figures."""
        increments, units, q, dq = self._measured()
        tolerance = self.settings.options.start_tolerance
        hint = "check plant.options.increments_per_revolution, gear_ratio, polarity and position_offset"
        start = self.scenario.initial.q
        for j, name in enumerate(self.joints):
            where = f"joint {name} (node {self.nodes[j].id}): 0x6064 = {increments[j]} increments reads q = {q[j]:.4g} rad"
            if start is not None and abs(q[j] - start[j]) > tolerance:
                raise ScenarioError(f"{where}, the scenario starts at initial.q = {start[j]:g} rad (more than "
                                    f"plant.options.start_tolerance = {tolerance:g} rad apart): {hint}")
            low, high = self.robot.model.lowerPositionLimit[j], self.robot.model.upperPositionLimit[j]
            if not low <= q[j] <= high:
                raise ScenarioError(f"{where}, outside the joint's limits [{low:g}, {high:g}] rad: {hint}")
        began = time.monotonic()
        for _ in range(AT_REST_CYCLES):
            self._fresh()
        _, after_units, after, after_dq = self._measured()
        moved = (after - q) / max(time.monotonic() - began, self.period)
        said = (dq + after_dq) / 2
        for j, name in enumerate(self.joints):
            if abs(said[j] - moved[j]) > max(self.settings.options.standstill, 0.5 * abs(moved[j])):
                raise ScenarioError(f"joint {name} (node {self.nodes[j].id}): 0x606C = {after_units[j]} reads "
                                    f"q̇ = {said[j]:.4g} rad/s while 0x6064 moves {moved[j]:.4g} rad/s: check "
                                    "plant.options.velocity_unit and gear_ratio")

    def _power_on_faults(self) -> None:
        """A servo found in FAULT: refused with its 0x603F, or reset where plant.options.fault_reset says so."""
        faulted = [node for node in self.nodes if node.state in FAULTS]
        if not faulted:
            return
        found = "; ".join(f"node {node.id} in {node.state}{self._error_code(node)}" for node in faulted)
        if not self.settings.options.fault_reset:
            raise RuntimeError(f"at power-on {found}: find its cause, or set plant.options.fault_reset = true to "
                               "reset it before tick 0")
        self._notes.append(f"at power-on {found}: reset (plant.options.fault_reset)")

    def _switch_on(self, node: BaseNode402) -> None:
        """Mode 10, then to SWITCHED ON through BaseNode402's transitions (a fault reset from FAULT)."""
        node.check_statusword()  # first-hand: before any TPDO the statusword reads 0
        node.op_mode = CST_NAME  # it logs, not raises, what goes wrong: hence the check
        if (mode := node.op_mode) != CST_NAME:
            raise RuntimeError(f"node {node.id} does not take mode 10 ({CST_NAME}): it shows {mode}")
        try:
            node.state = SWITCHED_ON
        except (RuntimeError, ValueError) as err:
            raise RuntimeError(f"node {node.id}: {err}, stuck in {node.state}") from None

    def _enable_operation(self, nodes: list[BaseNode402]) -> None:
        """Enable operation with the gravity torque of the measured pose as the target, until every
        servo shows OPERATION ENABLED (its brake open), within plant.options.enable_timeout."""
        if not nodes:
            return
        self._fresh()
        target = self.scaling.per_mille(self.robot.gravity(self._measured()[2]), self.rated)
        for node in nodes:
            node.rpdo_pointers[TARGET_TORQUE].raw = target[self.nodes.index(node)]
            node.controlword = ENABLE
        timeout = self.settings.options.enable_timeout
        deadline = time.monotonic() + timeout
        while waiting := [node for node in nodes if node.state != ENABLED]:
            if problems := [f"node {node.id} in {node.state}{self._error_code(node)}" for node in waiting
                            if node.state in FAULTS]:
                raise RuntimeError("at enable operation: " + "; ".join(problems))
            if time.monotonic() > deadline:
                raise RuntimeError("; ".join(f"node {node.id} in {node.state}, not {ENABLED}, {timeout:g} s after "
                                             "enable operation (its brake?)" for node in waiting))
            self._fresh()

    # --- the ticks --------------------------------------------------------------------------

    def read(self) -> Reading:
        timeout = self.settings.options.sync_timeout
        self.cycle.start()
        self.network.sync.transmit()
        silent = self.cycle.wait(timeout)
        if self.booted:
            raise RuntimeError(", ".join(f"node {node}" for node in sorted(set(self.booted)))
                               + " sent a boot-up message mid-run: it rebooted, its mapping and power state gone")
        if silent:
            raise TimeoutError(", ".join(f"{pdo.name} (COB-ID 0x{pdo.cob_id:X})" for pdo in silent)
                               + f" not received within {timeout * 1e3:g} ms of the SYNC")
        self.waited += 1
        if problems := [f"node {node.id} {why}{self._error_code(node)}" for node in self.nodes
                        if (why := trouble(node.state, self.commanded, self.waited, self.patience))]:
            raise RuntimeError("; ".join(problems))
        _, _, q, dq = self._measured()
        limited = any(node.statusword & INTERNAL_LIMIT for node in self.nodes)
        applied = self.scaling.torque(self._actual(TORQUE_ACTUAL), self.rated) if limited else None
        return Reading(q, dq, applied)

    def _actual(self, index: int) -> list[int]:
        return [node.tpdo_values[index] for node in self.nodes]

    def _error_code(self, node: BaseNode402) -> str:
        if node.state not in FAULTS:
            return ""
        try:
            return f" (error code 0x603F = 0x{node.sdo[ERROR_CODE].raw:04X})"
        except SdoError:
            return " (its error code 0x603F unanswered)"

    def write(self, tau: np.ndarray) -> None:
        self._command(ENABLE, self.scaling.per_mille(tau, self.rated))

    def hold(self) -> None:
        """Quick stop: each servo stops and holds by its own quick-stop reaction, whose torque is its own (None)."""
        self._command(QUICK_STOP_COMMAND, [0] * len(self.nodes))

    def _command(self, controlword: int, per_mille: list[int]) -> None:
        if self.cycle is None:  # never configured (enable() failed): no servo was switched on
            return
        if controlword != self.commanded:
            self.commanded, self.waited = controlword, 0
        for node, value in zip(self.nodes, per_mille):
            node.rpdo_pointers[TARGET_TORQUE].raw = value
            node.controlword = controlword  # into the synchronous RPDO, which BaseNode402 leaves to us to send
            node.rpdo_pointers[CONTROLWORD].pdo_parent.transmit()

    # --- every end ----------------------------------------------------------------------------

    def stop(self) -> None:
        """The controlled stop (the module's docstring); raises naming every servo that faulted, went
        silent or did not stop."""
        if self.cycle is None or self.stopped:
            return
        self.stopped = True
        timeout = self.settings.options.stop_timeout
        began = time.monotonic()
        with cycling(self.network, self.nodes, self.period):
            silent = self._fresh(strict=False)  # a node that rebooted or left the bus: the others stop all the same
            talking = [node for node in self.nodes if node not in silent]
            before = {node: node.state for node in talking}
            for node in talking:
                if node.state == ENABLED:
                    node.rpdo_pointers[TARGET_TORQUE].raw = 0
                    found = self.read_back[self.nodes.index(node)]
                    node.controlword = DISABLE_OPERATION if found[DISABLE_OPERATION_OPTION] == 1 else QUICK_STOP_COMMAND
            rest = dict.fromkeys(talking, 0)

            def stopped(node: BaseNode402) -> bool:
                """At its stop's end state (switched off, or SWITCHED ON after its disable operation) or,
                in QUICK STOP ACTIVE, at rest for AT_REST_CYCLES SYNCs."""
                still = abs(self._measured()[3][self.nodes.index(node)]) < self.settings.options.standstill
                rest[node] = rest[node] + 1 if still else 0
                return node.state != ENABLED and (node.state != QUICK_STOP or rest[node] >= AT_REST_CYCLES)

            moving = self._until(talking, stopped, timeout, silent)
            for node in talking:
                if node.state in (QUICK_STOP, SWITCHED_ON, READY) and node not in moving and node not in silent:
                    node.controlword = DISABLE_VOLTAGE  # at rest, or braked by the servo's own 0x605C reaction
            self._until(talking, lambda node: node.state in (SWITCH_ON_DISABLED, *FAULTS), timeout, silent)
        self._notes.append(f"the stop, under SYNC for {(time.monotonic() - began) * 1e3:.0f} ms: " + "; ".join(
            f"node {node.id} {before[node]} -> {node.state}" for node in talking))
        problems = [f"node {node.id} silent (no TPDOs: rebooted, or off the bus?)" if node in silent else
                    f"node {node.id} in {node.state}{self._error_code(node)}" for node in self.nodes
                    if node in silent or node.state != SWITCH_ON_DISABLED]
        if problems:
            raise RuntimeError("at the stop: " + "; ".join(problems) + " (a fault is never reset at the end)")

    def _until(self, nodes: list[BaseNode402], done, timeout: float, silent: list[BaseNode402]) -> list[BaseNode402]:
        """SYNC after SYNC, until `done` holds for every node of `nodes` still talking, or `timeout`;
        returns those it did not hold for (those that fell silent go into `silent`)."""
        deadline = time.monotonic() + timeout
        while (waiting := [node for node in nodes if node not in silent and not done(node)]) \
                and time.monotonic() < deadline:
            silent.extend(self._fresh(waiting, strict=False))
        return waiting

    def close(self) -> None:
        """Look at the statuswords afresh, stop what stop() did not, and release the bus. It runs
        after any error too, so what fails here is one line on stderr, not an exception that would
        hide the first one."""
        if self.network is None:
            return
        try:
            if self.cycle is not None:
                for node in self.nodes:  # fresh, whether or not SYNCs still run
                    try:
                        node.tpdo_values[STATUSWORD] = node.sdo[STATUSWORD].raw
                    except SdoError as err:
                        print(f"cia402: at close: {err}", file=sys.stderr)
                if any(node.state in (ENABLED, QUICK_STOP) for node in self.nodes):
                    self.stopped = False
                    self.stop()
                for node in self.nodes:
                    node.nmt.state = "PRE-OPERATIONAL"
        except Exception as err:  # whatever the bus does now, the bus is still to be released
            print(f"cia402: at close: {type(err).__name__}: {err}", file=sys.stderr)
        finally:
            if self.heartbeat is not None:
                self.heartbeat.stop()
            self.network.disconnect()
            self.network = None
