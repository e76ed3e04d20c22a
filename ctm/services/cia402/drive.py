"""The CiA 402 drive: CANopen servos in cyclic synchronous torque (mode 10), over python-can.

Every tick, read() sends one SYNC and waits for every node's TPDOs of that cycle (statusword,
position, mode display; velocity); write() sends each node's RPDO (controlword, target torque,
mode), which the servo takes in at the next SYNC: latency 1, as on real servos. hold() sends the
quick stop command instead, and the servo holds by itself.

enable() configures the nodes by SDO the first time (NMT, PDO mapping, cycle period, rated
torque), then, with SYNC and RPDOs on periodic tasks as canopen's BaseNode402 expects, sets mode
10 and steps each node's power state machine to SWITCHED ON, resetting a fault on the way. The
last step, enable operation, rides on the first write(), so that a servo's brake is released at
the SYNC where the first torque takes effect, not while it would hold zero torque (on a re-arm,
a servo in QUICK STOP ACTIVE resumes the same way). close() switches every servo off and the
nodes to NMT pre-operational, and releases the bus.

Threads: canopen's notifier thread receives (TPDOs, SDO responses) and hands each cycle's TPDOs
over to the tick loop through `Cycle`; everything else runs in the runtime's thread.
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
from canopen.sdo import SdoCommunicationError

from ctm.common.drive import Drive, Reading
from ctm.common.scenario import Scenario, ScenarioError, per_joint
from ctm.common.setup import robot_of
from ctm.services.cia402.dictionary import (CIA402, CONTROLWORD, CST_NAME, CYCLE_PERIOD, DEVICE_TYPE, ERROR_CODE,
                                        POSITION_ACTUAL, RATED_TORQUE, RPDOS, TARGET_TORQUE, TPDOS, VELOCITY_ACTUAL,
                                        filters, map_pdos, master_hears, servo_dictionary)
from ctm.services.cia402.power import ENABLED, FAULT, FAULT_REACTION, QUICK_STOP, SWITCH_ON_DISABLED, SWITCHED_ON
from ctm.services.cia402.settings import (PER_MILLE_MAX, bus_kwargs, from_increments, new_network, settings_of,
                                      to_per_mille)

ENABLE = State402.CW_OPERATION_ENABLED
QUICK_STOP_COMMAND = State402.CW_QUICK_STOP
STANDING = (SWITCHED_ON, QUICK_STOP, ENABLED)  # where the cyclic enable operation takes a servo on by itself
# canopen's timeouts (SDO 0.3 s, a state change 0.4 s, a TPDO 0.2 s) suit an idle machine: on a
# loaded one a virtual bus can answer later. A real servo answers in milliseconds either way, so
# the longer ones only make a failure take longer to be reported.
SDO_TIMEOUT_S = 1.0
NODE_TIMEOUTS_S = {"TIMEOUT_SWITCH_OP_MODE": 2.0, "TIMEOUT_SWITCH_STATE_FINAL": 4.0,
                   "TIMEOUT_SWITCH_STATE_SINGLE": 2.0, "TIMEOUT_CHECK_TPDO": 1.0}


def trouble(state: str, commanded: int | None, waited: int, patience: int) -> str | None:
    """Why a servo in `state` cannot go on, `waited` SYNCs after `commanded` was first sent (None: it can)."""
    if state in (FAULT, FAULT_REACTION):
        return f"in {state}"
    if commanded == ENABLE and state != ENABLED and waited > patience:
        return f"in {state}, not {ENABLED}, {waited} cycles after enable operation"
    return None


def unfit_rated(rated: np.ndarray, limit: np.ndarray) -> list[int]:
    """The joints whose limit exceeds what 0x6071 (INT16 ‰ of the rated torque) can express."""
    return np.flatnonzero(limit > rated * PER_MILLE_MAX + 1e-9).tolist()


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
    """The node with canopen's timeouts stretched (SDO_TIMEOUT_S, NODE_TIMEOUTS_S)."""
    node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
    for name, seconds in NODE_TIMEOUTS_S.items():
        setattr(node, name, seconds)
    return node


def configure(node: BaseNode402, period: float) -> float:
    """NMT pre-operational, check it is a CiA 402 device, map its PDOs and set its cycle period by SDO;
    returns its rated torque [N·m]."""
    node.nmt.state = "PRE-OPERATIONAL"
    try:
        device = node.sdo[DEVICE_TYPE].raw
    except SdoCommunicationError:
        raise ConnectionError(f"node {node.id} does not answer SDO: is it powered, on this bus, with this node id?"
                              ) from None
    if device & 0xFFFF != CIA402:
        raise ConnectionError(f"node {node.id} is not a CiA 402 device (device type 0x{device:08X})")
    map_pdos(node.rpdo.map, RPDOS)
    map_pdos(node.tpdo.map, TPDOS)
    node.rpdo.save()
    node.tpdo.save()
    node.sdo[CYCLE_PERIOD].raw = round(period * 1e6)
    return node.sdo[RATED_TORQUE].raw / 1000


class Cia402Drive(Drive):
    """CANopen CiA 402 servos in cyclic synchronous torque over python-can: one SYNC per tick."""

    measures_velocity = True
    latency = 1  # an RPDO takes effect at the next SYNC
    description = __doc__

    def __init__(self, scenario: Scenario) -> None:
        super().__init__(scenario)
        robot = robot_of(scenario)
        self.settings = settings_of(scenario, robot.dof)
        self.joints = robot.joint_names
        self.torque_limit = robot.torque_limit
        gateway = scenario.gateway.torque_limit  # what the gateway will let through, to check the scaling against
        self.passed = (self.torque_limit if gateway is None
                       else np.minimum(self.torque_limit, per_joint(gateway, robot.dof, "gateway.torque_limit")))
        self.patience = math.ceil(self.settings.options.enable_timeout / self.period)
        self.network: canopen.Network | None = None
        self.nodes: list[BaseNode402] = []
        self.cycle: Cycle | None = None
        self.rated = np.zeros(robot.dof)
        self.commanded: int | None = None  # the controlword sent every tick since `waited` SYNCs
        self.waited = 0

    def enable(self) -> None:
        """The first time, configure the nodes; then take each servo not standing to SWITCHED ON
        (the module's docstring says why not further)."""
        if self.network is None:
            self._open()
        behind = [node for node in self.nodes if node.state not in STANDING]
        if behind:
            with cycling(self.network, self.nodes, self.period):
                for node in behind:
                    self._switch_on(node)
        self.commanded, self.waited = None, 0

    def _open(self) -> None:
        ids = self.settings.node_ids
        self.network = new_network()
        self.nodes = [patient(BaseNode402(node_id, servo_dictionary(node_id))) for node_id in ids]
        for node in self.nodes:
            self.network.add_node(node)
        self.network.connect(**bus_kwargs(self.settings.options, filters(master_hears(ids))))
        self.rated = np.array([configure(node, self.period) for node in self.nodes])
        self._check_rated()
        for node in self.nodes:
            node.setup_402_state_machine(read_pdos=False)  # the PDOs as mapped: no SDO upload
            node.nmt.state = "OPERATIONAL"
        self.cycle = Cycle([pdo for node in self.nodes for pdo in node.tpdo.map.values() if pdo.enabled])

    def _check_rated(self) -> None:
        expected = self.settings.rated_torque
        if expected is not None and not np.allclose(self.rated, expected, rtol=0, atol=5e-4):
            raise ScenarioError(f"plant.options.rated_torque: {expected.tolist()} N·m, but the servos' 0x6076 say "
                                f"{self.rated.tolist()} N·m")
        if unfit := unfit_rated(self.rated, self.passed):
            raise ScenarioError(f"the torque limit of joints {unfit} exceeds what 0x6071 expresses (32.767 × the "
                                f"rated torque {self.rated[unfit].tolist()} N·m): lower gateway.torque_limit")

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

    def read(self) -> Reading:
        timeout = self.settings.options.sync_timeout
        self.cycle.start()
        self.network.sync.transmit()
        if silent := self.cycle.wait(timeout):
            raise TimeoutError(", ".join(f"{pdo.name} (COB-ID 0x{pdo.cob_id:X})" for pdo in silent)
                               + f" not received within {timeout * 1e3:g} ms of the SYNC")
        self.waited += 1
        if problems := [f"node {node.id} {why}{self._error_code(node)}" for node in self.nodes
                        if (why := trouble(node.state, self.commanded, self.waited, self.patience))]:
            raise RuntimeError("; ".join(problems))
        s = self.settings
        return Reading(from_increments(self._actual(POSITION_ACTUAL), s.counts_per_rad),
                       from_increments(self._actual(VELOCITY_ACTUAL), s.velocity_per_rad_s))

    def _actual(self, index: int) -> list[int]:
        return [node.tpdo_values[index] for node in self.nodes]

    def _error_code(self, node: BaseNode402) -> str:
        if node.state not in (FAULT, FAULT_REACTION):
            return ""
        try:
            return f" (error code 0x{node.sdo[ERROR_CODE].raw:04X})"
        except SdoCommunicationError:
            return " (its error code unanswered)"

    def write(self, tau: np.ndarray) -> None:
        self._command(ENABLE, to_per_mille(tau, self.rated))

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

    def close(self) -> None:
        """Switch the servos off and release the bus. It runs after any error too, so a servo that
        does not follow is one line on stderr, not an exception that would hide the first one."""
        if self.network is None:
            return
        try:
            if self.cycle is not None:
                self._switch_off()
        finally:
            self.network.disconnect()
            self.network = None

    def _switch_off(self) -> None:
        # A servo in FAULT stays there for its operator to see: switching it off would reset the fault.
        on = [node for node in self.nodes if node.state not in (FAULT, FAULT_REACTION, SWITCH_ON_DISABLED)]
        try:
            with cycling(self.network, self.nodes, self.period):
                for node in on:
                    node.state = SWITCH_ON_DISABLED
            for node in self.nodes:
                node.nmt.state = "PRE-OPERATIONAL"
        except Exception as err:  # whatever the bus does now, the bus is still to be released
            print(f"cia402: switching the servos off: {type(err).__name__}: {err}", file=sys.stderr)
