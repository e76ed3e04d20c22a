"""`ctm serve plant|controller|recorder`: one service of a distributed run, in this process.

`ctm run` starts all three on loopback. To spread them over machines, start each by hand with
the same scenario and `--run`, and endpoints (or a `--config`, see `deploy/`) that reach each other.
Exit codes: 0 done, 1 peers missing, incompatible or gone, or the drive failed, 2 bad arguments, 143 stopped
by a signal.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Callable, Optional

import msgspec
import typer
from rich.console import Console
from rich.markup import escape

from ctm.common.auth import RunKeyError
from ctm.common.keys import KeyExprError, check_run_id
from ctm.common.scenario import Scenario, ScenarioError, from_json, load_scenario
from ctm.runtime.runkey import read_key
from ctm.runtime.scheduling import RT_PRIORITY, realtime_priority

if TYPE_CHECKING:
    import zenoh

serve = typer.Typer(no_args_is_help=True, add_completion=False, help=__doc__)
err_console = Console(stderr=True, soft_wrap=True)  # one line per message, for logs and tails

ScenarioArg = Annotated[str, typer.Argument(help="built-in name, TOML path, or a resolved scenario .json")]
RunOpt = Annotated[str, typer.Option("--run", help="run id: the services of one run share it")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="FIELD=VALUE override, repeatable")]
ConnectOpt = Annotated[Optional[list[str]], typer.Option("--connect", help="Zenoh endpoint to connect to, repeatable")]
ListenOpt = Annotated[Optional[list[str]], typer.Option("--listen", help="Zenoh endpoint to listen on, repeatable")]
ConfigOpt = Annotated[Optional[Path], typer.Option("--config", help="Zenoh JSON5 config (default: $ZENOH_CONFIG, "
                                                                      "else a loopback peer)")]
def finite_seconds(value: float) -> float:
    """A wait in seconds: finite and positive (a NaN would compare as never expired)."""
    if not math.isfinite(value) or value <= 0:
        raise typer.BadParameter(f"{value}: expected a finite number of seconds > 0")
    return value


TimeoutOpt = Annotated[float, typer.Option("--peer-timeout", callback=finite_seconds,
                                           help="seconds to wait for the run's other services")]
LiveOpt = Annotated[Optional[int], typer.Option(min=1, max=65535, help="serve the run to Foxglove on this WebSocket port")]
KeyOpt = Annotated[Optional[Path], typer.Option(
    "--key-file", envvar="CTM_KEY_FILE", help="the run's secret key: the same file for its plant, controller and "
                                              "recorder (`ctm key --run RUN --out FILE` makes one)")]
FleetKeyOpt = Annotated[Optional[Path], typer.Option(
    "--fleet-key", envvar="CTM_FLEET_KEY", help="the fleet credential the agents hold (`ctm fleet-key`), "
                                                "which every request to them proves")]
DriveOpt = Annotated[Optional[str], typer.Option(
    "--drive", help="the drive behind the gateway: a name from `ctm drives`, or module:Class (sets plant.drive)")]
CpuReportOpt = Annotated[bool, typer.Option(
    "--cpu-report", hidden=True, help="print the CPU time this service used, as a `cpu` JSON line on stdout at exit")]
PriorityOpt = Annotated[int, typer.Option("--rt-priority", min=0, max=99,
                                          help="SCHED_FIFO priority in realtime runs (0: normal scheduling)")]


def scenario_of(source: str, sets: list[str] | None) -> Scenario:
    if source.endswith(".json"):
        if sets:
            raise ScenarioError("--set applies to TOML scenarios; a .json scenario is already resolved")
        try:
            return from_json(Path(source).read_bytes())
        except (OSError, msgspec.DecodeError, msgspec.ValidationError) as err:
            raise ScenarioError(f"{source}: {err}") from None
    return load_scenario(source, sets or [])


def run_key(path: Path | None, run: str) -> bytes:
    if path is None:
        raise RunKeyError(f"no key for run {run}: give --key-file FILE (or set CTM_KEY_FILE); `ctm key --run {run} "
                          "--out FILE` makes one, and the same file goes to the run's plant, controller and recorder")
    return read_key(path, run)


def _serve(service: str, body: Callable[[Scenario, zenoh.Config, bytes], None], source: str, sets: list[str] | None,
           run: str, connect: list[str] | None, listen: list[str] | None, config: Path | None, key_file: Path | None,
           priority: int = 0, cpu_report: bool = False) -> None:
    """Run `body` with the scenario, Zenoh config and run key; every failure becomes a message and an exit code."""
    import zenoh  # here, not at the top: the rest of `ctm` should not pay for importing it

    from ctm.common.drive import DriveFault
    from ctm.runtime.transport import PeerError, Stopped, size_runtime, zenoh_config

    code, message = 0, ""
    try:
        check_run_id(run)
        scenario = scenario_of(source, sets)
        key = run_key(key_file, run)
        size_runtime(scenario.clock.mode)
        # Before the session opens: its threads inherit the scheduling.
        with realtime_priority(priority if scenario.clock.mode == "realtime" else 0) as refused:
            if refused:
                err_console.print(f"{service}: SCHED_FIFO refused ({escape(refused)}): normal priority, expect more "
                                  "deadline misses on a busy machine", highlight=False)
            body(scenario, zenoh_config(connect or (), listen or (), config), key)
    except (ScenarioError, KeyExprError, RunKeyError, zenoh.ZError) as err:
        code, message = 2, str(err)
    except (PeerError, DriveFault) as err:
        code, message = 1, str(err)
    except Stopped:
        code, message = 143, "stopped by a signal"
    if message:
        err_console.print(f"[red]{service}:[/red] {escape(message)}", highlight=False)
        sys.stderr.flush()
    if cpu_report:
        from ctm.runtime.cputime import report_line

        print(report_line(), flush=True)
    raise typer.Exit(code)


@serve.command()
def plant(scenario: ScenarioArg, run: RunOpt, set_: SetOpt = None, connect: ConnectOpt = None,
          listen: ListenOpt = None, config: ConfigOpt = None, key_file: KeyOpt = None, peer_timeout: TimeoutOpt = 10.0,
          drive: DriveOpt = None,
          progress: Annotated[bool, typer.Option(help="print `progress <tick> <ticks>` lines on stdout")] = False,
          rt_priority: PriorityOpt = RT_PRIORITY, cpu_report: CpuReportOpt = False) -> None:
    """The gateway runtime with the scenario's drive behind it: publishes State (and Truth, from a
    simulator), applies Torque."""
    from ctm.services.gateway.service import main

    sets = [*(set_ or []), *([f"plant.drive={drive}"] if drive else [])]
    _serve("plant", lambda s, c, k: main(s, c, run, k, peer_timeout, progress), scenario, sets, run, connect, listen,
           config, key_file, rt_priority, cpu_report)


@serve.command()
def controller(scenario: ScenarioArg, run: RunOpt, set_: SetOpt = None, connect: ConnectOpt = None,
               listen: ListenOpt = None, config: ConfigOpt = None, key_file: KeyOpt = None,
               peer_timeout: TimeoutOpt = 10.0, rt_priority: PriorityOpt = RT_PRIORITY,
               cpu_report: CpuReportOpt = False) -> None:
    """The controller: one Torque and one Telemetry per State."""
    from ctm.services.controller.service import main

    _serve("controller", lambda s, c, k: main(s, c, run, k, peer_timeout), scenario, set_, run, connect, listen,
           config, key_file, rt_priority, cpu_report)


@serve.command()
def recorder(scenario: ScenarioArg, run: RunOpt,
             out: Annotated[Path, typer.Option(help="the MCAP to write")],
             set_: SetOpt = None, connect: ConnectOpt = None,
             listen: ListenOpt = None, config: ConfigOpt = None, key_file: KeyOpt = None,
             peer_timeout: TimeoutOpt = 10.0,
             live: LiveOpt = None, cpu_report: CpuReportOpt = False,
             ) -> None:
    """The recorder: everything the run publishes into one MCAP (and, with --live, to Foxglove)."""
    from ctm.services.recorder.service import main

    _serve("recorder", lambda s, c, k: main(s, c, run, out, k, peer_timeout, live), scenario, set_, run, connect,
           listen, config, key_file, cpu_report=cpu_report)


if __name__ == "__main__":
    serve()  # `python -m ctm.services.serve …`: what the launcher spawns, without the rest of the CLI's imports
