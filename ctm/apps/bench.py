"""`ctm bench`: qualify this machine for a scenario before connecting hardware.

Every figure stands beside a baseline measured in the same invocation, on the same machine state:

- core: one controller step (decode a State → encode its Torque and Telemetry) and one plant
  tick (the gateway and the drive's integration), against the bare library calls of one plant
  tick of the old integrator (16 ABA for Pinocchio, the `mj_step` sub-steps for MuJoCo), over the
  States of a real closed-loop run replayed; and what authenticating a message costs.
- loop: a realtime run over Zenoh on this machine (or placed on agents: `--on`, the deployment's
  loop), its deadline misses and round trips, against a bare zenoh-python ping-pong at the same
  rate, size and scheduling (ctm.apps.pingpong, on this machine); and the peak resident memory of each
  service (as its agent measures it, when placed).
- lockstep: lockstep ticks per second over Zenoh (start-up taken out: a long run minus a short
  one), against its bound: the in-process loop and the back-to-back ping-pong in series; and the
  CPU time a tick costs each service, by thread (its loop, Zenoh's pools), against the CPU time
  of the in-process loop's tick.

Each part has a verdict against the scenario's rate. What a part measures is imported when it runs,
so that `ctm` itself starts without the numerical core.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Callable, Optional

import numpy as np
import typer

from ctm.common.result import RunResult, as_dict
from ctm.common.scenario import Scenario
from ctm.runtime.scheduling import RT_PRIORITY
from ctm.services.serve import ConfigOpt, ConnectOpt, FleetKeyOpt, ListenOpt

if TYPE_CHECKING:
    from ctm.common.drive import Drive

Runner = Callable[[Scenario, Path], RunResult]  # a realtime run, as ctm.apps.launch.run_distributed gives it

PARTS = ("core", "loop", "lockstep")


def percentiles(values_ns: list[int] | np.ndarray, quantiles: tuple[str, ...] = ("p50", "p99")) -> dict:
    values = np.asarray(values_ns, dtype=float) / 1e3
    found = {"p50": np.percentile(values, 50), "p99": np.percentile(values, 99), "max": values.max()}
    return {q: float(found[q]) for q in quantiles}


# ---------------------------------------------------------------------------------------------- core

def core(scenario: Scenario) -> dict:
    """One controller step and one plant tick over a replayed closed-loop run, and their baselines."""
    from ctm.common.loop import ControllerSide, DelayLine, PlantSide
    from ctm.common.messages import CODECS
    from ctm.common.setup import robot_of
    from ctm.services.gateway.drives import open_drive

    drive = open_drive(scenario, robot_of(scenario).dof)
    plant, controller, line = PlantSide(scenario, drive), ControllerSide(scenario), DelayLine(scenario.delay)
    decode, encode_torque, encode_telemetry = (CODECS["state"].decode, CODECS["torque"].encode,
                                               CODECS["telemetry"].encode)
    clock = time.perf_counter_ns
    controller_ns, plant_ns, bare_ns = [], [], []
    bare = bare_plant_calls(drive)
    while not plant.done:
        started = clock()
        payload = CODECS["state"].encode(plant.observe())
        sampled = clock()
        state = decode(payload)
        torque, telemetry = controller.step(state)
        encode_torque(torque), encode_telemetry(telemetry)
        stepped = clock()
        plant.apply(line.push(torque))
        applied = clock()
        controller_ns.append(stepped - sampled)
        plant_ns.append((sampled - started) + (applied - stepped))
        bare_ns.append(bare())
    warm = slice(min(100, len(plant_ns) // 10), None)  # the first ticks pay for caches and allocations
    result = {"scenario": scenario.name, "engine": scenario.plant.drive, "ticks": len(plant_ns),
              "controller_us": percentiles(controller_ns[warm]), "plant_us": percentiles(plant_ns[warm]),
              "plant_bare_us": percentiles(bare_ns[warm]), "auth_us": authentication_cost()}
    result["plant_ratio"] = result["plant_us"]["p50"] / result["plant_bare_us"]["p50"]
    budget = 1e6 * scenario.period
    used = result["controller_us"]["p99"] + result["plant_us"]["p99"]
    result["verdict"] = (f"{used:.0f} µs of computing per tick (p99 of both sides) in a {budget:.0f} µs period: "
                         + ("fits" if used < 0.5 * budget else "TIGHT" if used < budget else "DOES NOT FIT"))
    return result


def bare_plant_calls(drive: Drive) -> Callable[[], int]:
    """The time [ns] of the bare library calls of one plant tick at the drive's current state: MuJoCo's
    mj_step, or those of the Pinocchio plant's ETDRK4 (RigidBodyPlant.library_calls)."""
    physics = drive.physics
    if drive.engine == "mujoco":
        import mujoco

        model, twin = physics.model, mujoco.MjData(physics.model)

        def mj_steps() -> int:
            twin.qpos[:], twin.qvel[:] = physics.data.qpos, physics.data.qvel
            started = time.perf_counter_ns()
            mujoco.mj_step(model, twin, nstep=physics.substeps)
            return time.perf_counter_ns() - started
        return mj_steps
    tau = np.zeros(drive.nominal.dof)

    def library_calls() -> int:
        started = time.perf_counter_ns()
        physics.library_calls(tau)
        return time.perf_counter_ns() - started
    return library_calls


def authentication_cost(rounds: int = 20000) -> dict:
    """Sealing one 130-byte message and checking it, as every message of a run is [µs]."""
    from ctm.common.auth import Sealer, Verifier, new_key

    key, payload, channel = new_key(), bytes(130), "ctm/bench/state"
    sealer, verifier = Sealer(key, channel, "plant"), Verifier(key)
    started = time.perf_counter_ns()
    for _ in range(rounds):
        verifier.verify(channel, payload, sealer.seal(payload))
    return {"tag_and_check": (time.perf_counter_ns() - started) / rounds / 1e3}


# ---------------------------------------------------------------------------------------------- loop

def loop(scenario: Scenario, out: Path, rt_priority: int = RT_PRIORITY, runner: Runner | None = None) -> dict:
    """A realtime run of `scenario` over Zenoh, here (or by `runner`: placed on agents), beside a
    bare ping-pong of its State's size on this machine."""
    from ctm.apps.launch import run_distributed
    from ctm.apps.pingpong import ping

    realtime = scenario_in(scenario, "realtime")
    baseline = ping(realtime.duration, realtime.clock.rate, state_size(realtime), rt_priority=rt_priority)
    run = (runner or (lambda chosen, to: run_distributed(chosen, to, progress=False, rt_priority=rt_priority)))(
        realtime, out)
    steps = run.closing.seq if run.closing and run.closing.seq is not None else run.steps
    figures = as_dict(run)  # the run's own figures, spelled as in its result
    result = {"scenario": scenario.name, "seconds": realtime.duration, "steps": steps, "gateway": figures["gateway"],
              "rtt_us": figures.get("rtt_us"), "baseline_rtt_us": baseline["rtt_us"], "sched_fifo": baseline["sched_fifo"],
              "rss_mb": {name: round(mb, 1) for name, mb in run.rss_mb.items()}, "outcome": run.outcome,
              "mcap": run.mcap, **({"placement": run.placement} if run.placement else {})}
    if result["rtt_us"]:
        result["rtt_ratio"] = {q: result["rtt_us"][q] / baseline["rtt_us"][q] for q in ("p50", "p99", "max")}
    counts = run.gateway
    share = counts.missed / max(1, steps)
    result["verdict"] = (f"{100 * share:.2f} % deadline misses, at most {counts.max_consecutive_misses} in a row "
                         f"(the watchdog trips at {realtime.gateway.watchdog_misses}): "
                         + ("fit for realtime" if share <= 0.001 and not counts.watchdog else
                            "marginal" if share <= 0.01 and not counts.watchdog else "NOT fit"))
    return result


def state_size(scenario: Scenario) -> int:
    """The bytes of a State of the scenario's arm in a run (without velocities, as a method that
    estimates them gets it), without opening its drive: a placed drive may exist only on its own machine, and a real one opened here
    would take its bus from the plant."""
    from ctm.common.messages import CODECS, State
    from ctm.common.setup import robot_of

    joints = [0.1] * robot_of(scenario).dof
    return len(CODECS["state"].encode(State(seq=scenario.steps, t=scenario.duration, q=joints, safe=False,
                                            applied=joints, applied_seq=scenario.steps, applied_as="command",
                                            misses=0, rtt_us=500.0)))


def scenario_in(scenario: Scenario, mode: str) -> Scenario:
    import msgspec

    return msgspec.structs.replace(scenario, clock=msgspec.structs.replace(scenario.clock, mode=mode))


# ------------------------------------------------------------------------------------------ lockstep

def lockstep(scenario: Scenario, out: Path) -> dict:
    """Lockstep ticks per second over Zenoh against the in-process loop and the bare transport, and
    the CPU time a tick costs each service (by thread pool) against the in-process loop's."""
    import msgspec

    from ctm.apps.inproc import run_inproc
    from ctm.apps.launch import run_distributed
    from ctm.apps.pingpong import ping

    long = scenario_in(scenario, "lockstep")
    short = msgspec.structs.replace(long, duration=0.2 * long.duration)
    ticks = long.steps - short.steps
    inproc_cpu = []
    for chosen in (short, short, long):  # the first pays for this process's first imports and caches
        started, cpu = time.perf_counter(), time.process_time()
        run_inproc(chosen)
        inproc_cpu.append(time.process_time() - cpu)
    inproc = long.steps / (time.perf_counter() - started)
    inproc_us = 1e6 * (inproc_cpu[2] - inproc_cpu[1]) / ticks
    transport = ping(rate=0.0, count=5000, rt_priority=0)  # back to back, at normal priority as lockstep runs
    round_trips = 1e6 / transport["rtt_us"]["p50"]
    spans, runs = [], []
    for chosen in (short, long):
        started = time.perf_counter()
        runs.append(run_distributed(chosen, out, progress=False))
        spans.append(time.perf_counter() - started)
    # The long run's pace from the plant's progress (start-up and ending left out); else the long run
    # minus the short.
    ticks_per_s = runs[1].ticks_per_s or ticks / (spans[1] - spans[0])
    bound = 1.0 / (1.0 / inproc + 1.0 / round_trips)  # a tick's computing and its round trip, in series
    factor = ticks_per_s * long.period
    cpu = cpu_per_tick(runs[0], runs[1], ticks)
    cpu_ratio = cpu["all"] / inproc_us
    return {"scenario": scenario.name, "ticks_per_s": ticks_per_s, "bound_ticks_per_s": bound,
            "of_bound": ticks_per_s / bound, "realtime_factor": factor, "inproc_ticks_per_s": inproc,
            "transport_round_trips_per_s": round_trips, "cpu_us_per_tick": cpu, "inproc_cpu_us_per_tick": inproc_us,
            "cpu_ratio": cpu_ratio, "cpu_pools_us_per_tick": pools_per_tick(runs[0], runs[1], ticks),
            "verdict": f"{factor:.2f}× real time, {ticks_per_s / bound:.2f} of the bound; a tick costs "
                       f"{cpu['all']:.0f} µs of CPU, {cpu_ratio:.1f}× the in-process loop's"}


def cpu_per_tick(short: RunResult, long: RunResult, ticks: int) -> dict[str, float]:
    """Each service's CPU time per tick [µs] (start-up taken out: the long run minus the short), and `all`."""
    per_tick = {name: 1e6 * (long.cpu[name].total_s - short.cpu[name].total_s) / ticks
                for name in long.cpu if name in short.cpu}
    return {**per_tick, "all": sum(per_tick.values())}


def pools_per_tick(short: RunResult, long: RunResult, ticks: int) -> dict[str, dict[str, float]]:
    """Each service's CPU time per tick [µs] by thread pool: `main` (its loop) and Zenoh's."""
    return {name: {pool: 1e6 * (seconds - short.cpu[name].pools.get(pool, 0.0)) / ticks
                   for pool, seconds in sorted(use.pools.items())}
            for name, use in long.cpu.items() if name in short.cpu}


def bench(scenario: Scenario, parts: tuple[str, ...], rt_priority: int = RT_PRIORITY,
          report: Callable[[str, dict], None] = lambda part, result: None, runner: Runner | None = None) -> dict:
    """The parts asked for, each reported as soon as it is measured (the loop by `runner`, if given)."""
    results = {}
    with tempfile.TemporaryDirectory(prefix="ctm-bench-") as out:
        for part in parts:
            if part == "core":
                results[part] = core(scenario)
            elif part == "loop":
                results[part] = loop(scenario, Path(out), rt_priority, runner)
            else:
                results[part] = lockstep(scenario, Path(out))
            report(part, results[part])
    return results


# ------------------------------------------------------------------------------------------ command

def rows_of(part: str, result: dict) -> list[tuple[str, str, str, str]]:
    """(figure, measured, baseline, ratio) rows of one part, for the table."""
    def us(d: dict | None, q: str) -> str:
        return "—" if not d else f"{d[q]:.1f}"

    if part == "core":
        return [("controller step p50 / p99 [µs]", f"{us(result['controller_us'], 'p50')} / "
                 f"{us(result['controller_us'], 'p99')}", "", ""),
                ("plant tick p50 / p99 [µs]", f"{us(result['plant_us'], 'p50')} / {us(result['plant_us'], 'p99')}",
                 f"{us(result['plant_bare_us'], 'p50')} / {us(result['plant_bare_us'], 'p99')}",
                 f"{result['plant_ratio']:.2f}×"),
                ("authenticate a message [µs]", f"{result['auth_us']['tag_and_check']:.2f}", "", "")]
    if part == "loop":
        rows = [("placed", ", ".join(f"{service} on {agent}" for service, agent in result["placement"].items()),
                 "this machine", "")] if "placement" in result else []
        rows += [("deadline misses", f"{result['gateway']['missed']} of {result['steps']}", "", ""),
                ("most misses in a row", str(result["gateway"]["max_consecutive_misses"]), "", "")]
        for q in ("p50", "p99", "max"):
            ratio = f"{result['rtt_ratio'][q]:.2f}×" if "rtt_ratio" in result else ""
            rows.append((f"round trip {q} [µs]", us(result["rtt_us"], q), us(result["baseline_rtt_us"], q), ratio))
        rows += [(f"resident memory, {name} [MB]", f"{mb:.0f}", "", "") for name, mb in result["rss_mb"].items()]
        return rows
    cpu, pools = result["cpu_us_per_tick"], result["cpu_pools_us_per_tick"]
    return [("lockstep ticks/s", f"{result['ticks_per_s']:.0f}", f"{result['bound_ticks_per_s']:.0f}",
             f"{result['of_bound']:.2f}"),
            ("real-time factor", f"{result['realtime_factor']:.2f}×", "", ""),
            ("in-process ticks/s", f"{result['inproc_ticks_per_s']:.0f}", "", ""),
            ("bare round trips/s", f"{result['transport_round_trips_per_s']:.0f}", "", ""),
            ("CPU per tick, all services [µs]", f"{cpu['all']:.0f}", f"{result['inproc_cpu_us_per_tick']:.0f} in process",
             f"{result['cpu_ratio']:.2f}×"),
            *((f"CPU per tick, {name} [µs]", f"{cpu[name]:.0f}",
               ", ".join(f"{pool} {us:.0f}" for pool, us in pools[name].items() if us >= 0.5), "")
              for name in pools)]


def command(
    scenario: Annotated[str, typer.Option(help="built-in scenario name or TOML path")] = "paper-panda6",
    part: Annotated[Optional[list[str]], typer.Option(help="core, loop or lockstep, repeatable [default: all]")] = None,
    seconds: Annotated[float, typer.Option(help="simulated seconds of each run")] = 10.0,
    method: Annotated[Optional[str], typer.Option(help="override control.method")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="FIELD=VALUE override, repeatable")] = None,
    rt_priority: Annotated[int, typer.Option("--rt-priority", min=0, max=99,
                                             help="SCHED_FIFO priority of the loop part (0: normal)")] = RT_PRIORITY,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object, a key per part")] = False,
    on: Annotated[Optional[list[str]], typer.Option(
        "--on", help="run the loop part on agents (`ctm agents`), as `ctm run --on`: the deployment's loop")] = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    config: ConfigOpt = None,
    fleet_key: FleetKeyOpt = None,
) -> None:
    """Measure this machine for a scenario, each figure beside its baseline from the same run, with
    a verdict against the scenario's rate; with --on, the loop of a deployment: its services on the
    agents of other machines. Exits 2 for invalid input."""
    import json

    from rich.console import Console
    from rich.table import Table

    from zenoh import ZError

    from ctm.common.agents import PlacementError
    from ctm.common.scenario import ScenarioError, load_scenario
    from ctm.apps.launch import LaunchError

    err, out = Console(stderr=True, soft_wrap=True), Console()
    parts = tuple(part or (("loop",) if on else PARTS))

    def refuse(why: str) -> None:
        err.print(f"[red]error:[/red] {why}", highlight=False)
        raise typer.Exit(2)

    if unknown := [p for p in parts if p not in PARTS]:
        refuse(f"--part {unknown[0]}: one of {', '.join(PARTS)}")
    if on and parts != ("loop",):
        refuse("--on places the loop part only (core and lockstep measure this machine): give --part loop")
    if (connect or listen or config) and not on:
        refuse("--connect, --listen and --config reach the agents of a placed loop: give --on")
    sets = [*(set_ or []), f"duration={seconds:g}", *([f"control.method={method}"] if method else [])]

    def show(name: str, result: dict) -> None:
        if as_json:
            return
        table = Table("figure", "measured", "baseline", "ratio", title=f"{name}: {result['scenario']}")
        for row in rows_of(name, result):
            table.add_row(*row)
        out.print(table)
        out.print(f"verdict: {result['verdict']}", highlight=False)

    try:
        chosen = load_scenario(scenario, sets)
        results = bench(chosen, parts, rt_priority, show, placed_runner(on, connect, listen, config, fleet_key,
                                                                                    rt_priority))
    except (ScenarioError, LaunchError, PlacementError, ValueError) as error:
        refuse(str(error))
    except ZError as error:
        refuse(f"Zenoh config: {error}")
    if as_json:
        print(json.dumps(results))


def placed_runner(on: list[str] | None, connect: list[str] | None, listen: list[str] | None, config: Path | None,
                  fleet_key: Path | None, rt_priority: int) -> Runner | None:
    """The realtime run of the loop part placed as `ctm run --on` places it (None: here)."""
    if not on:
        return None
    from ctm.common.agents import parse_on
    from ctm.apps.placement import run_placed
    from ctm.runtime.runkey import fleet_key_of
    from ctm.runtime.transport import zenoh_config

    wanted, zenoh, fleet = parse_on(on), zenoh_config(connect or (), listen or (), config), fleet_key_of(fleet_key)
    return lambda scenario, out: run_placed(scenario, wanted, out, zenoh, fleet, progress=False,
                                            rt_priority=rt_priority)
