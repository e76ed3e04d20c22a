"""Realtime paper-2link through the CiA 402 drive and its emulated servos, next to the same run with
the pinocchio drive, measured in the same invocation, at each rate asked for.

For each rate, first the baseline (the pinocchio drive: no bus), then the emulator process on a
bus of its own and the same run through `cia402:TimedCia402` (this file): the CiA 402 drive with
the time inside read() (SYNC → every TPDO) and write()/hold() taken, and the frames it sends and
receives counted from its first read() on. Reports deadline misses, overruns, watchdog trips and
round trips of both, the protocol's cost per tick, and the load the same frames would put on a
real 1 Mbit/s CAN bus (worst-case bit stuffing).

    python benchmarks/cia402.py [--seconds 10] [--rates 250 500 1000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import can
import numpy as np

from ctm.services.cia402.drive import Cia402Drive

# The plant process imports this module for TimedCia402: what only the benchmark needs (the
# launcher, the emulator, rich) is imported where it is used.

# The directory where TimedCia402, in the plant process, writes what it measured (RATE.json): set
# before the first run, since the launcher's forkserver, and so every plant, keeps the environment
# of that moment.
TIMES_ENV = "CTM_CIA402_TIMES"
BITRATE = 1_000_000
HERE = Path(__file__).resolve().parent


def frame_bits(dlc: int) -> int:
    """A classic CAN frame with an 11-bit id on the wire: 47 bits of frame, the data, and the worst
    case of stuffing (a bit after every 4 equal ones, over the 34 + 8·dlc bits it applies to)."""
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


class Frames(can.Listener):
    """Frames counted, and their bits on a real bus."""

    def __init__(self) -> None:
        self.count, self.bits = 0, 0

    def on_message_received(self, msg: can.Message) -> None:
        self.count += 1
        self.bits += frame_bits(msg.dlc)


class TimedCia402(Cia402Drive):
    """The CiA 402 drive, timed and its frames counted; the figures go to $CTM_CIA402_TIMES at close()."""

    def __init__(self, scenario) -> None:
        super().__init__(scenario)
        self.read_ns: list[int] = []
        self.write_ns: list[int] = []
        self.received, self.sent = Frames(), Frames()
        self.first = self.last = 0

    def read(self):
        began = time.perf_counter_ns()
        if not self.read_ns:  # from the first tick on: enable()'s SDO and periodic frames are not the cycle's
            self.first = began
            self._count_frames()
        reading = super().read()
        self.read_ns.append(time.perf_counter_ns() - began)
        return reading

    def _count_frames(self) -> None:
        self.network.notifier.add_listener(self.received)  # after the bus's COB-ID filters: the servos' frames
        send = self.network.send_message

        def counted(can_id: int, data: bytes, remote: bool = False) -> None:
            self.sent.on_message_received(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            send(can_id, data, remote)

        self.network.send_message = counted  # canopen sends each SYNC and RPDO through it

    def write(self, tau) -> None:
        self._timed(super().write, tau)

    def hold(self) -> None:
        self._timed(super().hold)

    def _timed(self, method, *args) -> None:
        began = time.perf_counter_ns()
        method(*args)
        self.last = time.perf_counter_ns()
        self.write_ns.append(self.last - began)

    def close(self) -> None:
        if self.read_ns:
            ticks, seconds = len(self.read_ns), (self.last - self.first) / 1e9
            frames, bits = self.sent.count + self.received.count, self.sent.bits + self.received.bits
            times_file(1 / self.period).write_text(json.dumps({
                "read_us": percentiles(self.read_ns), "write_us": percentiles(self.write_ns),
                "frames_per_tick": frames / ticks, "frames_per_s": frames / seconds,
                "bus_load_1mbit": bits / ticks / self.period / BITRATE}))
        super().close()


def times_file(rate: float) -> Path:
    return Path(os.environ[TIMES_ENV]) / f"{rate:.0f}.json"


def percentiles(samples_ns: list[int]) -> dict[str, float]:
    us = np.asarray(samples_ns) / 1e3
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


def run(drive: str, sets: list[str], out: Path) -> dict:
    from ctm.common.result import as_dict
    from ctm.common.scenario import load_scenario
    from ctm.apps.launch import run_distributed

    result = as_dict(run_distributed(load_scenario("paper-2link", ["clock.mode=realtime", f"plant.drive={drive}", *sets]),
                                     out, progress=False))
    counts = result["gateway"]
    return {key: result.get(key) for key in ("steps", "rtt_us", "steady_state_error")} | {
        "deadline_misses": counts["missed"], "overrun": counts["overrun"], "watchdog": counts["watchdog"]}


def measure(rate: float, seconds: float, out: Path) -> dict:
    """The baseline and the CiA 402 run at `rate`, one after the other."""
    from ctm.services.cia402.emulator import Process

    sets = [f"clock.rate={rate:g}", f"duration={seconds:g}"]
    baseline = run("pinocchio", sets, out)
    with Process("paper-2link", sets) as servos:
        cia402 = run("cia402:TimedCia402", servos.sets, out)
        servos.stop()
    protocol = json.loads(times_file(rate).read_text())
    return {"rate": rate, "seconds": seconds, "pinocchio": baseline, "cia402": cia402, "protocol": protocol}


def show(reports: list[dict]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="paper-2link realtime: the pinocchio drive (no bus) and the CiA 402 drive over udp_multicast")
    for column in ("rate [Hz]", "drive", "misses", "overrun", "watchdog", "round trip p50/p99/max [µs]",
                   "steady err [rad]"):
        table.add_column(column, justify="right")
    for r in reports:
        for drive in ("pinocchio", "cia402"):
            figures = r[drive]
            misses, rtt = figures["deadline_misses"], figures["rtt_us"]
            table.add_row(f"{r['rate']:g}", drive, f"{misses} ({100 * misses / figures['steps']:.1f} %)",
                          str(figures["overrun"]), str(figures["watchdog"]),
                          f"{rtt['p50']:.0f} / {rtt['p99']:.0f} / {rtt['max']:.0f}",
                          " ".join(f"{e:.3f}" for e in figures["steady_state_error"]))
    protocol = Table(title="the CiA 402 protocol per tick, inside the plant")
    for column in ("rate [Hz]", "read() p50/p99/max [µs]", "write() p50/p99/max [µs]", "frames/tick", "frames/s",
                   "1 Mbit/s bus load"):
        protocol.add_column(column, justify="right")
    for r in reports:
        p = r["protocol"]
        times = (" / ".join(f"{p[key][q]:.0f}" for q in ("p50", "p99", "max")) for key in ("read_us", "write_us"))
        protocol.add_row(f"{r['rate']:g}", *times, f"{p['frames_per_tick']:.2f}", f"{p['frames_per_s']:.0f}",
                         f"{100 * p['bus_load_1mbit']:.0f} %")
    Console(width=150).print(table, protocol)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rates", type=float, nargs="+", default=[250.0, 500.0, 1000.0])
    parser.add_argument("--out", type=Path, default=Path("runs/benchmarks"))
    parser.add_argument("--json", action="store_true", help="print a JSON list")
    args = parser.parse_args()
    # The plant process imports `cia402:TimedCia402` from here.
    os.environ["PYTHONPATH"] = os.pathsep.join([str(HERE), *filter(None, [os.environ.get("PYTHONPATH")])])
    with tempfile.TemporaryDirectory() as times:
        os.environ[TIMES_ENV] = times
        reports = [measure(rate, args.seconds, args.out) for rate in args.rates]
    if args.json:
        print(json.dumps(reports))
    else:
        show(reports)


if __name__ == "__main__":
    main()
