"""Emulated CiA 402 servos: one canopen LocalNode per joint of the scenario's robot, with the
project's simulator behind them, on the other end of a python-can bus.

    python -m ctm.services.cia402.command SCENARIO --set plant.options.channel=GROUP [--brake-ms 40 …]

All the servos of an arm are in one process, since its joints are coupled through its dynamics.
Each is an SDO server with the dictionary of services/cia402/dictionary.py, which a master maps
and configures like a real servo's, and it speaks its motor's units (services/cia402/settings.py:
encoder increments, rpm or 0.1 rpm, ‰ of the rated torque, through the gear). On each SYNC, in
canopen's notifier thread: every servo takes in the RPDOs received since the last SYNC and steps
its power state machine with their controlword (services/cia402/power.py); then it samples the
arm and sends its TPDOs; then the arm moves one period, each joint by what its servo does:

- torque: OPERATION ENABLED in mode 10, the target torque clamped to 0x6072 (statusword bit 11 then);
- hold: its own velocity loop holds where the stop began (QUICK STOP ACTIVE; a disable operation
  while its brake closes; an enable operation while the brake opens);
- free: no torque and the brake still open (a disable voltage while the brake closes, a fault);
- brake: the brake is on. A braked joint stops the whole emulated arm.

`Behaviour` is what a vendor's servo brings on top: brake opening and closing times (OPERATION
ENABLED shows once the brake is open), a SYNC watchdog (no SYNC for that long: FAULT 0x8700),
a heartbeat consumer 0x1016 with 0x6007 (the master's heartbeat lost: its option's reaction),
faults on demand (at power-on, after N SYNCs enabled, or at the stop) and a reboot after N SYNCs
(a boot-up message, NMT pre-operational, its PDO mapping gone). Between SYNCs that come late the
arm goes on moving in wall-clock time, on what applied last. Each change of state is a line on
stdout, a change that takes the torque off says how fast the joint was turning; "ready" is the
first line, once the servos listen.
"""

from __future__ import annotations

import random
import socket
import subprocess
import sys
import threading
import time
from typing import Literal

import msgspec
import numpy as np
from canopen.node import LocalNode
from canopen.pdo import PdoMap
from canopen.sdo import SdoAbortedError

from ctm.common.scenario import Scenario
from ctm.common.setup import robot_of
from ctm.services.cia402.dictionary import (ABORT_CONNECTION, CONSUMER_HEARTBEAT, CONTROLWORD, CST, CYCLE_PERIOD,
                                            DISABLE_OPERATION_OPTION, ERROR_CODE, HEARTBEAT, INTERNAL_LIMIT,
                                            MASTER_ID, MAX_TORQUE, MODES_DISPLAY, MODES_OF_OPERATION,
                                            POSITION_ACTUAL, RATED_TORQUE, STATUSWORD, SYNC,
                                            TARGET_TORQUE, TORQUE_ACTUAL, VELOCITY_ACTUAL, filters, servo_dictionary,
                                            servos_hear)
from ctm.services.cia402.power import (ENABLED, FAULT, QUICK_STOP, READY, SWITCH_ON_DISABLED, SWITCHED_ON,
                                       command_of, next_state, statusword)
from ctm.services.cia402.settings import Settings, bus_kwargs, default_rated_torque, new_network
from ctm.services.plant_sim.drive import PinocchioSimulator

POWER_ON_FAULT = 0x3220  # DC link undervoltage: what a servo shows that came up before its power stage
RUN_FAULT = 0x2310  # continuous overcurrent: a fault on demand mid-run or at the stop
SYNC_LOST = 0x8700  # the SYNC watchdog
HEARTBEAT_LOST = 0x8130  # the master's heartbeat (0x1016) lost
END_OF_SCENARIO = 0xFF00  # manufacturer specific: the emulated arm has no more disturbance to apply
SPARE_S = 60.0  # seconds of motion beyond the scenario's duration: SYNCs while the servos hold, re-arms
MODES = (0, CST)  # no mode yet, or cyclic synchronous torque
VALUE_RANGE_EXCEEDED = 0x06090030  # SDO abort code
Motion = Literal["torque", "hold", "free", "brake"]
TORQUE_STATES = (ENABLED, QUICK_STOP)
WATCH_S = 0.005  # how often the watchdogs look, at least [s]
AT_REST = 0.1  # [rad/s]: where a disable operation's stop ends and the brake starts closing


class Fault(msgspec.Struct, frozen=True):
    """A fault on demand: node `node` faults at `when` (power-on, stop: its first stop command once
    enabled, or the number of SYNCs since it was first enabled)."""

    node: int
    when: int | Literal["power-on", "stop"]


class Behaviour(msgspec.Struct, frozen=True, kw_only=True):
    brake_open_s: float = 0.0
    brake_close_s: float = 0.0
    sync_watchdog_s: float | None = None  # None: the servo does not monitor the SYNC
    max_torque: int = 32767  # 0x6072 [‰]
    faults: list[Fault] = []
    reboots: list[Fault] = []  # node, SYNCs since it was first enabled


class Servo:
    """One emulated servo: a LocalNode, its power state, its brake and what it applies."""

    def __init__(self, node: LocalNode, rated: float, cycle_us: int, behaviour: Behaviour) -> None:
        self.node = node
        self.rated = rated  # the motor's [N·m]
        self.cycle_us = cycle_us  # the period the arm moves per SYNC
        self.behaviour = behaviour
        self.open_cycles = round(behaviour.brake_open_s * 1e6 / cycle_us)
        self.close_cycles = round(behaviour.brake_close_s * 1e6 / cycle_us)
        self.state = SWITCH_ON_DISABLED
        self.opening: int | None = None  # SYNCs until the brake is open, after enable operation
        self.closing: int | None = None  # SYNCs until the brake is closed, after disable operation
        self.free_for = 0  # SYNCs the joint is free: the torque went off before the brake closed
        self.latched = False  # it stopped by itself: the controlword in force does not take it on again
        self.controlword = 0
        self.held_at: float | None = None
        self.enabled_for = -1  # SYNCs since first OPERATION ENABLED (−1: never)
        self.applied = 0  # ‰ applied over the last period (0x6077)
        self.limited = False
        self.speed = 0.0  # the joint's, for the lines a change of state prints
        self.actual = {STATUSWORD: statusword(SWITCH_ON_DISABLED), MODES_DISPLAY: 0, POSITION_ACTUAL: 0,
                       VELOCITY_ACTUAL: 0, TORQUE_ACTUAL: 0}
        self._defaults()
        node.add_read_callback(lambda index, subindex, od: self._live(index))  # SDO reads see the live values
        node.add_write_callback(self._check)
        if self.due("power-on"):
            self.state = FAULT
            self.node.sdo[ERROR_CODE].raw = POWER_ON_FAULT

    def _live(self, index: int) -> int | None:
        """An actual value as of now: the statusword of the state it is in, the rest as sampled at the last SYNC."""
        return self.statusword() if index == STATUSWORD else self.actual.get(index)

    def statusword(self) -> int:
        return statusword(self.state) | (INTERNAL_LIMIT if self.limited else 0)

    def _defaults(self) -> None:
        self.node.sdo[RATED_TORQUE].raw = round(self.rated * 1000)
        self.node.sdo[MAX_TORQUE].raw = self.behaviour.max_torque

    def due(self, when: int | str) -> bool:
        return any(f.node == self.node.id and f.when == when for f in self.behaviour.faults)

    def _check(self, index: int, subindex: int, od, data: bytes) -> None:
        """Refuse, as a servo would by an SDO abort, the mode it has not and a cycle other than its arm's."""
        value = od.decode_raw(data)
        if index == MODES_OF_OPERATION and value not in MODES:
            raise SdoAbortedError(VALUE_RANGE_EXCEEDED)
        if index == CYCLE_PERIOD and value != self.cycle_us:
            print(f"node {self.node.id}: refused a cycle period of {value} µs: the emulated arm moves {self.cycle_us} "
                  "µs per SYNC (give the emulator the run's clock.rate)", flush=True)
            raise SdoAbortedError(VALUE_RANGE_EXCEEDED)

    def value(self, index: int, subindex: int = 0) -> int:
        """An object's value as the servo sees it (not through `sdo[index].raw`, which formats a log line each time)."""
        od = self.node.object_dictionary[index]
        od = od[subindex] if subindex or not hasattr(od, "decode_raw") else od
        return od.decode_raw(self.node.get_data(index, subindex))

    def take_in(self) -> None:
        """The values of the RPDOs received since the last SYNC take effect (those not received stay
        as they were); the controlword steps the power state machine, the brake its own way."""
        previous = self.controlword  # the one in force at the last SYNC
        for rpdo in self.node.rpdo.map.values():
            if rpdo.enabled and rpdo.is_received:
                rpdo.is_received = False
                self._take(rpdo)
        controlword = self.controlword = self.value(CONTROLWORD)
        command = command_of(controlword, previous)
        if self.latched and controlword == previous:  # stopped by itself: only a new command takes it on
            return
        self.latched = False
        if self.state == ENABLED and command in ("quick stop", "switch on") and self.due("stop"):
            self.fault(RUN_FAULT, "at the stop")
            return
        self._step(next_state(self.state, controlword, previous))

    def _step(self, after: str) -> None:
        """To `after`, through the brake: an enable operation shows OPERATION ENABLED once the brake
        is open; a disable operation (0x605C = 1) holds until the brake is closed, then shows SWITCHED ON."""
        if after == ENABLED and self.state in (READY, SWITCHED_ON) and self.open_cycles:
            self.become(SWITCHED_ON)
            if self.opening is None:
                self.opening = self.open_cycles
            return
        self.opening = None
        if after == SWITCHED_ON and self.state == ENABLED and self.value(DISABLE_OPERATION_OPTION) == 1:
            if self.closing is None:
                self.closing = max(1, self.close_cycles)
            return
        self.closing = None
        self.become(after)

    def _take(self, rpdo: PdoMap) -> None:
        """An RPDO's values into the dictionary: a frame too short, or a value refused, is one line."""
        if len(rpdo.data) * 8 < rpdo.length:
            print(f"node {self.node.id}: {rpdo.name} of {len(rpdo.data)} bytes where {rpdo.length // 8} are mapped: "
                  "ignored", flush=True)
            return
        for var in rpdo:
            try:
                self.node.set_data(var.index, var.subindex, var.get_data())
            except SdoAbortedError as err:
                print(f"node {self.node.id}: {rpdo.name}'s value of 0x{var.index:04X} refused: {err}", flush=True)

    def become(self, state: str, error_code: int = 0, why: str = "") -> None:
        if state == self.state:
            return
        reset = " (fault reset)" if self.state == FAULT else ""
        off = self.state in TORQUE_STATES and state not in TORQUE_STATES and self.closing is None
        if off:  # the torque goes off now: the joint is free until the brake closes
            self.free_for, self.held_at = self.close_cycles, None
        if state == ENABLED and self.enabled_for < 0:
            self.enabled_for = 0
        self.node.sdo[ERROR_CODE].raw = error_code
        speed = f" at {self.speed:.3f} rad/s" if off else ""
        print(f"node {self.node.id}: {self.state} -> {state}{reset}{speed}{why}", flush=True)
        self.state = state

    def fault(self, code: int, why: str) -> None:
        self.opening = self.closing = None
        self.become(FAULT, code, f" (0x603F = 0x{code:04X}, {why})")

    def tick(self) -> None:
        """After a SYNC's motion: the brake's time passes, and what is due after so many SYNCs happens."""
        self.free_for = max(0, self.free_for - 1)
        if self.opening is not None:
            self.opening -= 1
            if self.opening <= 0:
                self.opening = None
                self.become(ENABLED)
        if self.closing is not None and abs(self.speed) < AT_REST:  # the brake closes on a joint at rest
            self.closing -= 1
            if self.closing <= 0:
                self.become(SWITCHED_ON, why=" (brake closed)")  # held until now: no free motion
                self.closing = None
        if self.enabled_for >= 0:
            self.enabled_for += 1
            if self.due(self.enabled_for):
                self.fault(RUN_FAULT, f"{self.enabled_for} SYNCs after it was enabled")
            if any(r.node == self.node.id and r.when == self.enabled_for for r in self.behaviour.reboots):
                self.reboot()

    def reboot(self) -> None:
        """Power cycled: boot-up message, NMT pre-operational, its dictionary back to defaults."""
        print(f"node {self.node.id}: reboots", flush=True)
        self.free_for, self.opening, self.closing, self.held_at = 0, None, None, None
        self.state, self.enabled_for = SWITCH_ON_DISABLED, -1
        self.node.data_store.clear()
        self._defaults()
        self.node.tpdo.read()
        self.node.rpdo.read()
        self.node.nmt.send_command(0x81)  # reset node: the boot-up message
        self.node.nmt.send_command(0x80)

    @property
    def motion(self) -> Motion:
        if self.state == ENABLED and self.mode == CST and self.closing is None:
            return "torque"
        if self.state in TORQUE_STATES:
            return "hold"
        return "free" if self.free_for else "brake"

    def send(self, increments: int, velocity: int) -> None:
        """Sample the joint into the actual values and send the TPDOs (NMT operational only)."""
        self.actual.update({STATUSWORD: self.statusword(), MODES_DISPLAY: self.mode, POSITION_ACTUAL: increments,
                            VELOCITY_ACTUAL: velocity, TORQUE_ACTUAL: self.applied})
        if self.node.nmt.state != "OPERATIONAL":
            return
        for tpdo in self.node.tpdo.map.values():
            if tpdo.enabled:
                for var in tpdo:
                    var.set_data(self.node.get_data(var.index, var.subindex))
                tpdo.transmit()

    @property
    def mode(self) -> int:
        return self.value(MODES_OF_OPERATION)

    def target(self) -> tuple[int, bool]:
        """The target torque [‰] within 0x6072, and whether it was clamped there."""
        target, most = self.value(TARGET_TORQUE), self.value(MAX_TORQUE)
        return max(-most, min(most, target)), abs(target) > most

    def read_pdos(self) -> None:
        """The PDO configuration a master wrote by SDO, in effect from NMT operational on."""
        if self.node.nmt.state == "OPERATIONAL":
            self.node.tpdo.read()
            self.node.rpdo.read()

    def master_heartbeat(self) -> float | None:
        """The master's heartbeat time this servo consumes [s] (0x1016 sub 1), None: not configured."""
        entry = self.value(CONSUMER_HEARTBEAT, 1)
        return (entry & 0xFFFF) / 1000 if entry >> 16 == MASTER_ID and entry & 0xFFFF else None

    def lost_master(self) -> None:
        """0x6007's reaction to the master's heartbeat lost."""
        option = self.value(ABORT_CONNECTION)
        if self.state not in TORQUE_STATES or option == 0:
            return
        if option == 1:
            self.fault(HEARTBEAT_LOST, "the master's heartbeat lost")
        else:
            self.become(SWITCH_ON_DISABLED if option == 2 else QUICK_STOP, why=" (the master's heartbeat lost)")
            self.latched = True


class Emulator:
    """The servos of one arm on one bus, and the arm: PinocchioSimulator ticked once per SYNC, and
    in wall-clock time while SYNCs are late."""

    def __init__(self, scenario: Scenario, settings: Settings, behaviour: Behaviour = Behaviour()) -> None:
        robot = robot_of(scenario)
        physics = msgspec.structs.replace(scenario, duration=scenario.duration + SPARE_S)
        self.arm, self.ticks = PinocchioSimulator(physics), physics.steps
        self.nominal, self.period, self.behaviour = robot, scenario.period, behaviour
        self.scaling = settings.scaling
        rated = (settings.rated_torque if settings.rated_torque is not None
                 else default_rated_torque(robot.torque_limit, self.scaling.gear))
        self.rated = np.asarray(rated, dtype=float)
        self.network = new_network()
        self.lock = threading.Lock()
        self.servos = [Servo(self.network.create_node(node_id, servo_dictionary(node_id)), torque,
                             round(scenario.period * 1e6), behaviour)
                       for node_id, torque in zip(settings.node_ids, self.rated.tolist())]
        self.last_sync = self.moved_to = self.last_heartbeat = time.monotonic()  # moved_to: the arm's time
        self.braked = True
        self.network.subscribe(0, self.on_nmt)  # after each node's own NMT handler: sees the new state
        self.network.subscribe(SYNC, self.on_sync)
        self.network.subscribe(HEARTBEAT + MASTER_ID, self.on_heartbeat)
        self.network.connect(**bus_kwargs(settings.options, filters(servos_hear(settings.node_ids))))
        self.running = True
        self.watch = threading.Thread(target=self._watch, daemon=True, name="watchdogs")
        self.watch.start()

    def on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self.lock:
            for servo in self.servos:
                servo.read_pdos()

    def on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.last_heartbeat = time.monotonic()

    def on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self.lock:
            self.last_sync = time.monotonic()
            for servo in self.servos:
                servo.take_in()
            reading = self.arm.read()
            dq = reading.dq if reading.dq is not None else self.arm.physics.dq  # a servo measures it either way
            dq = dq * 0 if self.braked else dq
            for servo, increments, velocity, speed in zip(self.servos, self.scaling.increments(reading.q),
                                                          self.scaling.velocity_units(dq), dq.tolist()):
                servo.speed = speed
                servo.send(increments, velocity)
            self.move()
            for servo in self.servos:
                servo.tick()

    def _watch(self) -> None:
        """The SYNC watchdog, the master's heartbeat, and the arm's motion while SYNCs are late."""
        interval = max(self.period, WATCH_S)
        woke = time.monotonic()
        while self.running:
            time.sleep(interval)
            with self.lock:
                now, slept = time.monotonic(), time.monotonic() - woke
                woke = now
                if slept > 10 * interval:  # the emulator itself was stopped (SIGSTOP): it cannot judge the bus
                    self.last_sync = self.last_heartbeat = self.moved_to = now
                silent = now - self.last_sync
                watchdog = self.behaviour.sync_watchdog_s
                for servo in self.servos:
                    if watchdog is not None and silent > watchdog and servo.state in TORQUE_STATES:
                        servo.fault(SYNC_LOST, f"no SYNC for {silent * 1e3:.0f} ms")
                    beat = servo.master_heartbeat()
                    if beat is not None and now - self.last_heartbeat > beat:
                        servo.lost_master()
                if silent > 1.5 * self.period:  # the arm does not wait for the master
                    while self.moved_to < now:
                        self.move()
                    for servo, speed in zip(self.servos, self.arm.physics.dq.tolist()):
                        servo.speed = 0.0 if self.braked else speed

    def move(self) -> None:
        """One period of motion, each joint by its servo's (the module's docstring)."""
        self.moved_to = max(self.moved_to, time.monotonic()) + self.period
        how = [servo.motion for servo in self.servos]
        q, dq = self.arm.physics.q, self.arm.physics.dq
        self.braked = "brake" in how
        if self.braked:
            for servo in self.servos:
                servo.applied, servo.limited, servo.held_at = 0, False, None
            return
        if self.arm.k >= self.ticks:
            print(f"the emulated arm's {self.ticks} ticks of scenario are over: the servos fault", flush=True)
            for servo in self.servos:
                servo.fault(END_OF_SCENARIO, "the emulated scenario is over")
            return
        for j, servo in enumerate(self.servos):
            if how[j] == "hold" and servo.held_at is None:
                servo.held_at = float(q[j])
        held = np.array([q[j] if s.held_at is None else s.held_at for j, s in enumerate(self.servos)])
        hold = self.nominal.gravity(q) + self.arm.stiffness * (held - q) - self.arm.damping * dq  # the servos' own loop
        holding = self.scaling.per_mille(hold, self.rated)
        per_mille = []
        for servo, what, keep in zip(self.servos, how, holding):
            value, servo.limited = servo.target() if what == "torque" else (keep if what == "hold" else 0, False)
            if what != "hold":
                servo.held_at = None
            most = servo.behaviour.max_torque
            servo.applied = max(-most, min(most, value))
            per_mille.append(servo.applied)
        self.arm.write(self.scaling.torque(per_mille, self.rated))

    def close(self) -> None:
        self.running = False
        self.watch.join()
        self.network.disconnect()


class Process:
    """The emulator as a child process on a udp_multicast bus of its own (a random group, a free
    port), as tests and benchmarks run it. `sets` are the run's overrides (clock.rate, …); once
    constructed (and ready), `self.sets` holds them with the bus's, for the run's drive."""

    def __init__(self, scenario: str, sets: list[str], args: tuple[str, ...] = ()) -> None:
        group = ".".join(["239", *(str(random.randrange(1, 255)) for _ in range(3))])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("", 0))
            port = sock.getsockname()[1]
        self.sets = [*sets, f"plant.options.channel={group}", f"plant.options.port={port}"]
        sets_args = [arg for assignment in self.sets for arg in ("--set", assignment)]
        self.proc = subprocess.Popen([sys.executable, "-m", "ctm.services.cia402.command", scenario, *sets_args,
                                      *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.ready = self.proc.stdout.readline()
        if not self.ready.startswith("ready"):
            raise RuntimeError(f"the emulator did not start: {self.ready}{self.proc.stderr.read()}")

    def stop(self) -> str:
        """SIGTERM; what it said after "ready". Raises if it did not exit cleanly."""
        self.proc.terminate()
        out, err = self.proc.communicate(timeout=30)
        if self.proc.returncode != 0:
            raise RuntimeError(f"the emulator exited with {self.proc.returncode}: {err}")
        return out

    def __enter__(self) -> Process:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()

