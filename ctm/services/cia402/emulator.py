"""Emulated CiA 402 servos: one canopen LocalNode per joint of the scenario's robot, with the
project's simulator behind them, on the other end of a python-can bus.

    python -m ctm.services.cia402.emulator SCENARIO --channel GROUP [--port PORT] [--set FIELD=VALUE …]

All the servos of an arm are in one process, since its joints are coupled through its dynamics.
Each is an SDO server with the dictionary of services/cia402/dictionary.py, which a master maps
and configures like a real servo's. On each SYNC, in canopen's notifier thread: every servo takes
in the RPDOs received since the last SYNC and steps its power state machine with their
controlword (services/cia402/power.py); then it samples the arm and sends its TPDOs; then the
arm moves one period: with the target torques, where every servo is in OPERATION ENABLED and mode
10; holding its position (the simulator's safe state), where some servo is in QUICK STOP ACTIVE
and the rest on; else not at all, its brakes on. The servos start in FAULT, as ones powered up
before their DC link, so a master has to reset the fault. Each change of state is a line on
stdout; "ready" is the first, once the servos listen.
"""

from __future__ import annotations

import random
import socket
import subprocess
import sys
from typing import Literal

import msgspec
import numpy as np
import typer
from canopen.node import LocalNode
from canopen.pdo import PdoMap
from canopen.sdo import SdoAbortedError

from ctm.common.scenario import Scenario
from ctm.common.setup import robot_of
from ctm.services.cia402.dictionary import (CONTROLWORD, CST, CYCLE_PERIOD, ERROR_CODE, MODES_DISPLAY,
                                        MODES_OF_OPERATION, POSITION_ACTUAL, RATED_TORQUE, STATUSWORD, SYNC,
                                        TARGET_TORQUE, VELOCITY_ACTUAL, filters, servo_dictionary, servos_hear)
from ctm.services.cia402.power import ENABLED, FAULT, QUICK_STOP, next_state, statusword
from ctm.services.cia402.settings import (Settings, bus_kwargs, default_rated_torque, from_per_mille, new_network,
                                      to_increments)
from ctm.services.plant_sim.drive import PinocchioSimulator

POWER_ON_FAULT = 0x3220  # DC link undervoltage: what a servo shows that came up before its power stage
END_OF_SCENARIO = 0xFF00  # manufacturer specific: the emulated arm has no more disturbance to apply
SPARE_S = 60.0  # seconds of motion beyond the scenario's duration: SYNCs while the servos hold, re-arms
MODES = (0, CST)  # no mode yet, or cyclic synchronous torque
VALUE_RANGE_EXCEEDED = 0x06090030  # SDO abort code


def motion(states: list[str], modes: list[int]) -> Literal["torque", "hold", "brake"]:
    """What the arm does over the coming period, from its servos' power states and modes."""
    if all(state == ENABLED and mode == CST for state, mode in zip(states, modes)):
        return "torque"
    if all(state in (ENABLED, QUICK_STOP) for state in states) and QUICK_STOP in states:
        return "hold"
    return "brake"


class Servo:
    """One emulated servo: a LocalNode, its power state, and its joint's scaling."""

    def __init__(self, node: LocalNode, counts_per_rad: float, velocity_per_rad_s: float, rated: float,
                 cycle_us: int) -> None:
        self.node = node
        self.counts_per_rad, self.velocity_per_rad_s, self.rated = counts_per_rad, velocity_per_rad_s, rated
        self.cycle_us = cycle_us  # the period the arm moves per SYNC
        self.state = FAULT
        self.actual = {STATUSWORD: statusword(FAULT), MODES_DISPLAY: 0, POSITION_ACTUAL: 0, VELOCITY_ACTUAL: 0}
        node.sdo[ERROR_CODE].raw = POWER_ON_FAULT
        node.sdo[RATED_TORQUE].raw = round(rated * 1000)
        node.add_read_callback(lambda index, subindex, od: self.actual.get(index))  # SDO reads see the live values
        node.add_write_callback(self._check)

    def _check(self, index: int, subindex: int, od, data: bytes) -> None:
        """Refuse, as a servo would by an SDO abort, the mode it has not and a cycle other than its arm's."""
        value = od.decode_raw(data)
        if index == MODES_OF_OPERATION and value not in MODES:
            raise SdoAbortedError(VALUE_RANGE_EXCEEDED)
        if index == CYCLE_PERIOD and value != self.cycle_us:
            print(f"node {self.node.id}: refused a cycle period of {value} µs: the emulated arm moves {self.cycle_us} "
                  "µs per SYNC (give the emulator the run's clock.rate)", flush=True)
            raise SdoAbortedError(VALUE_RANGE_EXCEEDED)

    def value(self, index: int) -> int:
        """An object's value as the servo sees it (not through `sdo[index].raw`, which formats a log line each time)."""
        return self.node.object_dictionary[index].decode_raw(self.node.get_data(index, 0))

    def take_in(self) -> None:
        """The values of the RPDOs received since the last SYNC take effect (those not received stay
        as they were); the controlword steps the power state machine."""
        previous = self.value(CONTROLWORD)
        for rpdo in self.node.rpdo.map.values():
            if rpdo.enabled and rpdo.is_received:
                rpdo.is_received = False
                self._take(rpdo)
        self.become(next_state(self.state, self.value(CONTROLWORD), previous))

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

    def become(self, state: str, error_code: int = 0) -> None:
        if state == self.state:
            return
        reset = " (fault reset)" if self.state == FAULT else ""
        self.node.sdo[ERROR_CODE].raw = error_code
        print(f"node {self.node.id}: {self.state} -> {state}{reset}", flush=True)
        self.state = state

    def send(self, q: float, dq: float) -> None:
        """Sample the joint into the actual values and send the TPDOs (NMT operational only)."""
        self.actual.update({STATUSWORD: statusword(self.state), MODES_DISPLAY: self.mode,
                            POSITION_ACTUAL: to_increments(q, self.counts_per_rad),
                            VELOCITY_ACTUAL: to_increments(dq, self.velocity_per_rad_s)})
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

    @property
    def torque(self) -> float:
        return from_per_mille(self.value(TARGET_TORQUE), self.rated)

    def read_pdos(self) -> None:
        """The PDO configuration a master wrote by SDO, in effect from NMT operational on."""
        if self.node.nmt.state == "OPERATIONAL":
            self.node.tpdo.read()
            self.node.rpdo.read()


class Emulator:
    """The servos of one arm on one bus, and the arm: PinocchioSimulator ticked once per SYNC."""

    def __init__(self, scenario: Scenario, settings: Settings) -> None:
        robot = robot_of(scenario)
        physics = msgspec.structs.replace(scenario, duration=scenario.duration + SPARE_S)
        self.arm, self.ticks = PinocchioSimulator(physics), physics.steps
        rated = settings.rated_torque if settings.rated_torque is not None else default_rated_torque(robot.torque_limit)
        self.network = new_network()
        joints = zip(settings.node_ids, settings.counts_per_rad.tolist(), settings.velocity_per_rad_s.tolist(),
                     rated.tolist())
        self.servos = [Servo(self.network.create_node(node_id, servo_dictionary(node_id)), counts, velocity, torque,
                             round(scenario.period * 1e6)) for node_id, counts, velocity, torque in joints]
        self.network.subscribe(0, self.on_nmt)  # after each node's own NMT handler: sees the new state
        self.network.subscribe(SYNC, self.on_sync)
        self.network.connect(**bus_kwargs(settings.options, filters(servos_hear(settings.node_ids))))

    def on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        for servo in self.servos:
            servo.read_pdos()

    def on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        for servo in self.servos:
            servo.take_in()
        reading = self.arm.read()
        dq = reading.dq if reading.dq is not None else self.arm.physics.dq  # a servo measures it either way
        for servo, q, v in zip(self.servos, reading.q.tolist(), dq.tolist()):
            servo.send(q, v)
        self.move(motion([s.state for s in self.servos], [s.mode for s in self.servos]))

    def move(self, how: str) -> None:
        if how != "brake" and self.arm.k >= self.ticks:
            print(f"the emulated arm's {self.ticks} ticks of scenario are over: the servos fault", flush=True)
            for servo in self.servos:
                servo.become(FAULT, END_OF_SCENARIO)
        elif how == "torque":
            self.arm.write(np.array([servo.torque for servo in self.servos]))
        elif how == "hold":
            self.arm.hold()

    def close(self) -> None:
        self.network.disconnect()


class Process:
    """The emulator as a child process on a udp_multicast bus of its own (a random group, a free
    port), as tests and benchmarks run it. `sets` are the run's overrides (clock.rate, …); once
    constructed (and ready), `self.sets` holds them with the bus's, for the run's drive."""

    def __init__(self, scenario: str, sets: list[str]) -> None:
        group = ".".join(["239", *(str(random.randrange(1, 255)) for _ in range(3))])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("", 0))
            port = sock.getsockname()[1]
        self.sets = [*sets, f"plant.options.channel={group}", f"plant.options.port={port}"]
        args = [arg for assignment in self.sets for arg in ("--set", assignment)]
        self.proc = subprocess.Popen([sys.executable, "-m", "ctm.services.cia402.emulator", scenario, *args],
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


if __name__ == "__main__":
    from ctm.services.cia402.command import emulate

    typer.run(emulate)
