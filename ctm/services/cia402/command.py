"""`ctm emulate cia402`: emulated CiA 402 servos for the CiA 402 drive to run against.

The command alone, with what it runs imported when it runs, so that `ctm` starts without loading
python-can, canopen and the simulator.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Annotated, Optional

import typer

from ctm.runtime.scheduling import RT_PRIORITY


def emulate(
    scenario: Annotated[str, typer.Argument(help="built-in scenario name or TOML path: the arm, and plant.options")],
    channel: Annotated[Optional[str], typer.Option(help="the bus channel (sets plant.options.channel)")] = None,
    port: Annotated[Optional[int], typer.Option(help="udp_multicast's port (sets plant.options.port)")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="FIELD=VALUE override, repeatable")] = None,
    rt_priority: Annotated[int, typer.Option(
        "--rt-priority", min=0, max=99, help="SCHED_FIFO priority of the servos' thread (0: normal)")] = RT_PRIORITY,
    brake_ms: Annotated[float, typer.Option("--brake-ms", min=0, help="brake opening and closing time [ms]")] = 0.0,
    sync_watchdog_ms: Annotated[Optional[float], typer.Option(
        "--sync-watchdog-ms", min=0, help="no SYNC for this long: the enabled servos fault (0x8700)")] = None,
    max_torque: Annotated[int, typer.Option(
        "--max-torque", min=0, max=32767, help="0x6072 of every servo [‰ of its rated torque]")] = 32767,
    fault: Annotated[Optional[list[str]], typer.Option(
        "--fault", help="NODE:WHEN, repeatable: WHEN power-on, stop, or N SYNCs after it was first enabled")] = None,
    reboot: Annotated[Optional[list[str]], typer.Option(
        "--reboot", help="NODE:N, repeatable: the node reboots N SYNCs after it was first enabled")] = None,
) -> None:
    """Emulated CiA 402 servos of the scenario's arm on a python-can bus, until SIGTERM or SIGINT."""
    import can

    from ctm.common.scenario import ScenarioError, load_scenario
    from ctm.common.setup import robot_of
    from ctm.runtime.scheduling import realtime_priority
    from ctm.services.cia402.emulator import Behaviour, Emulator
    from ctm.services.cia402.settings import settings_of
    sets = [*(set_ or []), *([f"plant.options.channel={channel}"] if channel else []),
            *([f"plant.options.port={port}"] if port is not None else [])]
    try:
        chosen = load_scenario(scenario, sets)
        settings = settings_of(chosen, robot_of(chosen).dof)
        behaviour = Behaviour(brake_open_s=brake_ms / 1e3, brake_close_s=brake_ms / 1e3, max_torque=max_torque,
                              sync_watchdog_s=None if sync_watchdog_ms is None else sync_watchdog_ms / 1e3,
                              faults=[_when(spec, "--fault") for spec in fault or []],
                              reboots=[_when(spec, "--reboot") for spec in reboot or []])
    except ScenarioError as err:
        print(f"emulator: {err}", file=sys.stderr)
        raise typer.Exit(2)
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    bus = f"{settings.options.interface} {settings.options.channel}"
    try:
        with realtime_priority(rt_priority) as refused:  # the notifier thread, started here, keeps it
            emulator = Emulator(chosen, settings, behaviour)
    except (can.CanError, OSError) as err:
        print(f"emulator: cannot open the bus {bus}: {err}", file=sys.stderr)
        raise typer.Exit(1)
    try:
        if refused:
            print(f"emulator: SCHED_FIFO refused ({refused}): normal priority", file=sys.stderr)
        ids = ", ".join(map(str, settings.node_ids))
        states = ", ".join(sorted({servo.state for servo in emulator.servos}))
        print(f"ready: {len(emulator.servos)} servos (nodes {ids}) of {chosen.robot} on {bus}, in {states}", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        emulator.close()


def _when(spec: str, option: str):
    """`NODE:WHEN` of --fault (WHEN power-on, stop or a number of SYNCs) or `NODE:N` of --reboot, as a Fault."""
    from ctm.common.scenario import ScenarioError
    from ctm.services.cia402.emulator import Fault

    node, _, when = spec.partition(":")
    named = ("power-on", "stop") if option == "--fault" else ()
    if not node.isdigit() or not (when in named or when.isdigit()):
        expected = "NODE:WHEN (WHEN power-on, stop or a number of SYNCs)" if named else "NODE:N (a number of SYNCs)"
        raise ScenarioError(f"{option} {spec}: expected {expected}")
    return Fault(int(node), int(when) if when.isdigit() else when)


if __name__ == "__main__":  # `ctm emulate cia402` without the rest of the CLI (the tests' servos)
    typer.run(emulate)
