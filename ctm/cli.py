"""The `ctm` command line."""

from __future__ import annotations

import json
import math
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import msgspec
import typer
from rich.markup import escape

from ctm.common.scenario import METHODS, ScenarioError, builtin_names, load_scenario
from ctm.runtime.output import console, err_console, fail
from ctm.services.serve import ConfigOpt, ConnectOpt, FleetKeyOpt, ListenOpt, serve
from ctm.services.cia402.command import emulate as emulate_cia402

if TYPE_CHECKING:
    from ctm.common.result import RunResult

app = typer.Typer(no_args_is_help=True, add_completion=False, help=__doc__)
app.add_typer(serve, name="serve")
emulate = typer.Typer(no_args_is_help=True, add_completion=False, help="Emulated hardware for a drive to run against.")
app.add_typer(emulate, name="emulate")
emulate.command("cia402")(emulate_cia402)


MethodName = Enum("MethodName", {name: name for name in METHODS}, type=str)  # --method's choices


def scenario_from_cli(name: str, method: MethodName | None, overrides: list[str] | None, mode: str | None = None,
                      allow_unstable: bool = False, drive: str | None = None):
    """The scenario with --method, --mode, --drive, --allow-unstable and --set applied, or a clean exit naming the problem."""
    sets = list(overrides or [])
    if drive is not None:
        sets.append(f"plant.drive={drive}")
    if allow_unstable:
        sets.append("control.allow_unstable=true")
    if method is not None:
        sets.append(f"control.method={method.value}")
    if mode is not None:
        sets.append(f"clock.mode={mode}")
    try:
        return load_scenario(name, sets)
    except ScenarioError as err:
        fail(str(err))


@app.command()
def scenarios() -> None:
    """List the built-in scenarios."""
    for name in builtin_names():
        scenario = load_scenario(name)
        console.print(f"[bold]{name}[/bold]  {scenario.robot}, {scenario.control.method}, "
                      f"{scenario.duration:g} s — {scenario.description}", highlight=False)


@app.command()
def gains(
    wc: Annotated[float, typer.Option(help="ω_c: K_p = ω_c², K_v = 2ω_c [rad/s]")] = 10.0,
    wo: Annotated[float, typer.Option(help="ω_o: L_p = 2ω_o, L_v = ω_o² [rad/s]")] = 30.0,
    lpsi: Annotated[float, typer.Option(help="L_ψ of the robust integrator")] = 21600.0,
    rate: Annotated[float, typer.Option(help="loop rate [Hz]")] = 1000.0,
    delay: Annotated[int, typer.Option(help="transport delay [ticks], 0 or 1")] = 0,
    method: Annotated[MethodName, typer.Option(help="control method")] = MethodName.PM,
    discretisation: Annotated[str, typer.Option(help="observer sampling: exact or euler")] = "exact",
    inertia_scale: Annotated[float, typer.Option(help="β = M⁻¹M̂ of the plant (1: exact model)")] = 1.0,
    model: Annotated[Optional[Path], typer.Option(
        help="an identified model (`ctm identify`): also check at the extremes of β between it (the arm) and "
             "its robot's written-down model (the controller's, without control.model)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON object")] = False,
) -> None:
    """Check a gain set: A_F and A_L eigenvalues, the Routh bound, the sampled closed loop.

    Exits 0 when every check passes, 1 when any fails, 2 for invalid input (a bandwidth ≤ 0, say)."""
    import numpy as np

    from ctm.common.methods import Gains, make_estimate
    from ctm.common.stability import check

    for name, value in (("--wc", wc), ("--wo", wo), ("--lpsi", lpsi), ("--rate", rate), ("--inertia-scale", inertia_scale)):
        if not (math.isfinite(value) and value > 0):
            fail(f"{name} must be a finite number > 0, got {value:g}: invalid input, not a gain set to check")
    if delay < 0:
        fail("--delay must be 0 or more")
    g = Gains.from_bandwidths(np.array([wc]), np.array([wo]), np.array([lpsi]))
    try:
        estimate = make_estimate(method.value, g, 1.0 / rate, discretisation)
    except ValueError as err:
        fail(str(err))
    report = check(method.value, estimate, g, 1.0 / rate, delay, inertia_scale)
    found = None if model is None else identified_inertia_ratio(model)
    extremes = [] if found is None else [check(method.value, estimate, g, 1.0 / rate, delay, beta) for beta in found]
    if as_json:
        print(json.dumps({
            "method": method.value, "wc": wc, "wo": wo, "lpsi": lpsi, "rate": rate, "delay": delay,
            "discretisation": discretisation, "inertia_scale": inertia_scale,
            "continuous_stable": report.continuous_stable, "discrete_stable": report.discrete_stable,
            "routh_bound": report.routh_bound[0], "spectral_radius": report.spectral_radius[0],
            "eigenvalues": {k: [[p.real, p.imag] for p in v] for k, v in report.continuous_poles[0].items()},
            "failures": report.failures(),
            **({} if found is None else {"identified_inertia_scale": list(found),
                                         "identified_spectral_radius": [r.spectral_radius[0] for r in extremes],
                                         "identified_stable": all(r.stable for r in extremes)}),
        }))
    else:
        for name, poles in report.continuous_poles[0].items():
            console.print(f"{name:4} eigenvalues: " + ", ".join(f"{p.real:.4g}{p.imag:+.4g}j" for p in poles))
        if method.value == "PM":
            verdict = "ok" if lpsi < report.routh_bound[0] else "VIOLATED"
            console.print(f"Routh bound L_ψ < L_p·L_v = {report.routh_bound[0]:.6g}: {verdict}")
        console.print(f"continuous: {'stable' if report.continuous_stable else 'UNSTABLE'}")
        console.print(f"sampled at {rate:g} Hz, delay {delay}, {discretisation}: spectral radius "
                      f"{report.spectral_radius[0]:.6f} → {'stable' if report.discrete_stable else 'UNSTABLE'}")
        for beta, extreme in zip(found or (), extremes):
            console.print(f"the arm as identified against its written-down model, β = {beta:.4f}: spectral radius "
                          f"{extreme.spectral_radius[0]:.6f} → {'stable' if extreme.stable else 'UNSTABLE'}",
                          highlight=False)
    raise typer.Exit(0 if report.stable and all(r.stable for r in extremes) else 1)


def identified_inertia_ratio(path: Path) -> tuple[float, float]:
    """The range of β = M⁻¹M̂ between an identified model (the arm) and its robot's written-down model (the
    controller's), or a clean exit naming the problem."""
    import numpy as np

    from ctm.common.identification import inertia_ratio
    from ctm.common.identified import ModelError, read_model
    from ctm.common.robots import load_robot

    try:
        identified = read_model(path)
        written = load_robot(identified.robot)
    except (ModelError, ValueError, FileNotFoundError) as err:
        fail(f"--model: {err}")
    if identified.joints != written.joint_names:
        fail(f"--model {path}: its joints ({', '.join(identified.joints)}) are not those of robot {identified.robot}")
    return inertia_ratio(written, written.with_bodies(np.array(identified.bodies, dtype=float)))


@app.command()
def run(
    scenario: Annotated[str, typer.Argument(help="built-in scenario name or TOML path")] = "paper-2link",
    method: Annotated[Optional[MethodName], typer.Option(help="override control.method")] = None,
    mode: Annotated[Optional[str], typer.Option(help="lockstep or realtime (override clock.mode)")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="FIELD=VALUE override, repeatable")] = None,
    inproc: Annotated[bool, typer.Option("--inproc", help="plant and controller in this process, no Zenoh")] = False,
    drive: Annotated[Optional[str], typer.Option(
        help="the drive behind the gateway: a name from `ctm drives`, or module:Class (sets plant.drive)")] = None,
    allow_unstable: Annotated[bool, typer.Option("--allow-unstable",
                                                 help="run even if the gains fail the sampled stability check")] = False,
    out: Annotated[Path, typer.Option(help="directory for the MCAP log")] = Path("runs"),
    live: Annotated[Optional[int], typer.Option(min=1, max=65535,
                                                help="show the run in Foxglove: WebSocket port (e.g. 8765)")] = None,
    rt_priority: Annotated[Optional[int], typer.Option(
        "--rt-priority", min=0, max=99, help="SCHED_FIFO priority of a realtime plant and controller "
                                              "(default 20 where allowed; 0: normal scheduling)")] = None,
    on: Annotated[Optional[list[str]], typer.Option(
        "--on", help="place the services on agents (`ctm agents`): plant=NAME,controller=NAME,recorder=NAME, each "
                     "an agent's name or LABEL=VALUE (plant=drive=true); also a [deploy] table in the scenario")] = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    config: ConfigOpt = None,
    fleet_key: FleetKeyOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON object")] = False,
) -> None:
    """Run a scenario and print its per-joint metrics and outcome. Exits 0 if the outcome is ok, 3 if
    it is degraded, safe-state or aborted, 2 for invalid input, 1 if the run failed before it had a
    log, 130 or 143 if Ctrl-C or SIGTERM stopped it (after finalising the log).

    With --on (or a [deploy] table) the agents of other machines start the services, and the log
    comes back into --out here; --connect/--listen/--config are this command's Zenoh to reach them."""
    from ctm.common.agents import PlacementError, deployment, parse_on
    from ctm.common.metrics import evaluate
    from ctm.common.setup import validate
    from ctm.apps.inproc import run_inproc
    from ctm.apps.launch import LaunchError, OutputError, run_distributed
    from ctm.apps.tables import show

    if inproc and live is not None:
        fail("--live shows a distributed run; drop --inproc")
    chosen = scenario_from_cli(scenario, method, set_, mode, allow_unstable, drive)
    try:
        wanted = {} if inproc else {**deployment(scenario, set_ or []), **parse_on(on or [])}
    except (ScenarioError, PlacementError) as err:
        fail(str(err))
    if inproc and on:
        fail("--on places a distributed run's services on agents; drop --inproc")
    if (connect or listen or config) and not wanted:
        fail("--connect, --listen and --config reach the agents of a placed run: give --on (a local run needs none)")
    if wanted and live is not None:
        fail("--live serves a local run's recorder to Foxglove; a placed run has none here")
    try:
        if inproc:
            validate(chosen)
            result = evaluate(run_inproc(chosen))
        elif wanted:
            result = placed_run(chosen, wanted, out, connect, listen, config, fleet_key, not as_json, rt_priority)
        else:
            result = run_distributed(chosen, out, progress=not as_json, live=live, rt_priority=rt_priority)
    except (ScenarioError, OutputError, PlacementError) as err:
        fail(str(err))
    except LaunchError as err:
        fail(str(err), code=1)
    if result.failure:
        err_console.print(f"[yellow]the run did not end cleanly:[/yellow]\n{escape(result.failure)}", highlight=False)
    show(result, as_json)
    raise typer.Exit(128 + result.signal if result.signal else 0 if result.outcome == "ok" else 3)


def zenoh_options(connect: list[str] | None, listen: list[str] | None, config: Path | None):
    """The Zenoh config of --connect, --listen and --config (or $ZENOH_CONFIG), or a clean exit naming the problem."""
    import zenoh

    from ctm.runtime.transport import zenoh_config

    try:
        return zenoh_config(connect or (), listen or (), config)
    except zenoh.ZError as err:
        fail(f"Zenoh config: {err}")


def placed_run(chosen, wanted: dict[str, str], out: Path, connect: list[str] | None, listen: list[str] | None,
               config: Path | None, fleet_key: Path | None, progress: bool, rt_priority: int | None) -> RunResult:
    from ctm.apps.placement import run_placed

    return run_placed(chosen, wanted, out, zenoh_options(connect, listen, config), fleet_of(fleet_key),
                      progress=progress, rt_priority=rt_priority)


def fleet_of(path: Path | None) -> bytes:
    """The fleet key of --fleet-key (or $CTM_FLEET_KEY), or a clean exit naming the problem."""
    from ctm.common.fleet import FleetKeyError
    from ctm.runtime.runkey import fleet_key_of

    try:
        return fleet_key_of(path)
    except FleetKeyError as err:
        fail(str(err))


@app.command()
def agents(
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    config: ConfigOpt = None,
    fleet_key: FleetKeyOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON list")] = False,
) -> None:
    """List the agents on the network (`ctm agent` on each machine): name, labels, ctm version, cores, load, services.

    Exits 0 (an empty list too), 1 if the network cannot be reached (a client config whose router is not there)."""
    import zenoh
    from rich.table import Table

    from ctm.common.agents import describe
    from ctm.apps.placement import Fleet, agents_on
    from ctm.runtime.zconfig import unseen_hint

    fleet = fleet_of(fleet_key)
    try:
        session = zenoh.open(zenoh_options(connect, listen, config))
    except zenoh.ZError as err:
        fail(f"cannot reach the agents' network: {err}", code=1)
    with session:
        found = agents_on(Fleet(session, fleet))
        mode = json.loads(zenoh_options(connect, listen, config).get_json("mode"))
        hint = "" if found else unseen_hint(session, mode)
    if as_json:
        print(json.dumps([msgspec.to_builtins(agent) for agent in found]))
        return
    if not found:
        console.print(describe(found) + (f"; this command has {hint}" if hint else ""), highlight=False,
                      soft_wrap=True)
        return
    table = Table("name", "labels", "host", "ctm", "cores", "load", "services")
    for agent in found:
        table.add_row(agent.name, " ".join(f"{k}={v}" for k, v in agent.labels.items()), agent.host,
                      f"{agent.version} ({agent.schema})", str(agent.cores), f"{agent.load:.2f}",
                      " ".join(agent.services) or "-")
    console.print(table)



@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True}, add_help_option=False)
def arm(ctx: typer.Context) -> None:
    """Re-arm a run's plant after its watchdog tripped, proving the run's key: `ctm arm RUN --key-file FILE
    [--connect ENDPOINT] [--config FILE] [--timeout S]` (`ctm arm --help`). Exits 0 once re-armed, 1 otherwise."""
    from ctm.apps.arm import main

    raise typer.Exit(main(ctx.args))


CAPABILITY_WORDS = {"lockstep": "lockstep", "velocity": "velocity", "truth": "truth", "clock": "own-clock"}


@app.command()
def drives(as_json: Annotated[bool, typer.Option("--json", help="print a JSON list")] = False) -> None:
    """List the drives a plant can run (the `ctm.drives` entry points) and what each can do."""
    from rich.table import Table

    from ctm.services.gateway.drives import listing

    rows = listing()
    if as_json:
        print(json.dumps(rows))
        return
    table = Table("name", "can", "latency", "what")
    for row in rows:
        can = [CAPABILITY_WORDS[key] for key in CAPABILITY_WORDS if row.get(key)] or ["-"]
        table.add_row(row["name"], " ".join(can) if "error" not in row else "?", str(row.get("latency", "?")),
                      row.get("description") or row.get("error", ""))
    console.print(table)


@app.command()
def key(out: Annotated[Path, typer.Option(help="the key file to write (readable by you only)")],
        run_id: Annotated[str, typer.Option("--run", help="the run the key is for: another run's services refuse it")]
        ) -> None:
    """Make a run key for one run: give the same file to its plant, controller and recorder
    (`--key-file`), which then accept only each other's messages. `ctm run` makes one per run by itself."""
    from ctm.common.keys import KeyExprError, check_run_id
    from ctm.runtime.runkey import write_key

    try:
        write_key(out, check_run_id(run_id))
    except KeyExprError as err:
        fail(str(err))
    except OSError as err:
        fail(f"--out {out}: {err.strerror or err}")
    console.print(f"wrote the key of run {run_id} to {out}", highlight=False)


@app.command("fleet-key")
def fleet_key_command(out: Annotated[Path, typer.Option(help="the fleet key file to write (readable by you only)")]
                      ) -> None:
    """Make a fleet credential: install the file on each agent's machine (`ctm agent --fleet-key`) and the
    operator's (`ctm run --on … --fleet-key`, or $CTM_FLEET_KEY); agents obey only requests that prove it."""
    from ctm.runtime.runkey import write_fleet_key

    try:
        write_fleet_key(out)
    except OSError as err:
        fail(f"--out {out}: {err.strerror or err}")
    console.print(f"wrote a fleet key to {out}: copy it to each agent's machine, over a channel you trust",
                  highlight=False)


@app.command()
def schema(
    out: Annotated[Optional[Path], typer.Option(help="write one <Name>.json per message, and RunResult.json, here")] = None,
) -> None:
    """Print the JSON Schemas of the wire messages (for gateways written without Python) and of a
    run's result (what `ctm run --json` and `ctm evaluate --json` print)."""
    from ctm.common import result
    from ctm.common.messages import SCHEMA_HASH, all_schemas

    schemas = all_schemas()
    if out is None:
        print(json.dumps({"schema_hash": SCHEMA_HASH, "messages": schemas, "result": result.schema()}, indent=2))
        return
    out.mkdir(parents=True, exist_ok=True)
    for name, body in {**schemas, "RunResult": result.schema()}.items():
        (out / f"{name}.json").write_text(json.dumps(body, indent=2))
    console.print(f"wrote {len(schemas) + 1} schemas to {out} (schema hash {SCHEMA_HASH})")


# Logs, reports, the paper's reproduction and campaigns.
from ctm.apps import bench as _bench, campaign as _campaign, evaluate as _evaluate, layout as _layout  # noqa: E402
from ctm.apps import report as _report, reproduce as _reproduce  # noqa: E402

app.command("evaluate")(_evaluate.command)
app.command("report")(_report.command)
app.command("campaign")(_campaign.command)
app.command("reproduce")(_reproduce.command)
app.command("bench")(_bench.command)
app.command("layout")(_layout.command)

# One agent per machine, which starts the services of placed runs there.
from ctm.apps import agent as _agent  # noqa: E402

app.command("agent")(_agent.command)

# From a log to a better model: excitation, identification, and estimators replayed on a recorded run.
from ctm.apps import excite as _excite, identify as _identify, replay as _replay  # noqa: E402

app.command("excite")(_excite.command)
app.command("identify")(_identify.command)
app.command("replay")(_replay.command)


if __name__ == "__main__":  # `python -m ctm.cli` (`python -m ctm.entry` is the `ctm` executable itself)
    app()
