"""Cost of one 1 kHz tick of the computing core, against the bare library calls it makes.

`measure`: the controller's tick needs CRBA + nonLinearEffects, the plant's the 16 ABA calls of the
RK4 it used to be (4 stages × 4 sub-steps); the baseline is exactly those Pinocchio calls, timed in
the same run, so the ratio says how much the Python around them costs on this machine, whatever
else the machine is doing. `plant_tick`: the plant alone, replaying the torques of a closed-loop
run, against the same baseline (Pinocchio) or the bare `mj_step` calls of the same ticks (MuJoCo).
Usage: python benchmarks/core_loop.py [--ticks N] [--plant-ticks N]
"""

from __future__ import annotations

import argparse
import time
from typing import Callable

import mujoco
import numpy as np
import pinocchio as pin

from common.loop import ControllerSide, DelayLine, PlantSide
from common.mujoco_model import MujocoPlant
from common.plant import RigidBodyPlant
from common.scenario import load_scenario
from common.setup import physics_of, robot_of
from common.trace import Trace
from ctm.inproc import run_inproc
from services.gateway.drives import open_drive

RK4_ABA_CALLS = 16  # the plant's ABA calls per tick before issue 12: classical RK4, 4 sub-steps


def best_of(repeats: int, fn) -> float:
    """Minimum wall time of `fn()` over repeats: the least disturbed measurement."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def measure(scenario_name: str, method: str, ticks: int) -> dict:
    scenario = load_scenario(scenario_name, [f"control.method={method}", f"duration={ticks / 1000 * 5}"])
    plant = PlantSide(scenario, open_drive(scenario, robot_of(scenario).dof))
    controller, line = ControllerSide(scenario), DelayLine(scenario.delay)

    def controller_ticks() -> None:
        for _ in range(ticks):
            state = plant.observe()
            torque, _ = controller.step(state)
            plant.apply(line.push(torque))

    loop = best_of(3, controller_ticks) / ticks
    model, data = plant.nominal.model, plant.nominal.data
    q, v, tau = pin.neutral(model), np.zeros(model.nv), np.zeros(model.nv)

    def bare_ticks() -> None:
        for _ in range(ticks):
            pin.crba(model, data, q)
            pin.nonLinearEffects(model, data, q, v)
            for _ in range(RK4_ABA_CALLS):
                pin.aba(model, data, q, v, tau)

    bare = best_of(3, bare_ticks) / ticks
    return {"scenario": scenario_name, "method": method, "tick_us": loop * 1e6, "pinocchio_us": bare * 1e6,
            "ratio": loop / bare, "headroom_at_1kHz": 1e-3 / loop}


def _bare_calls(plant: RigidBodyPlant | MujocoPlant, trace: Trace) -> Callable[[int, np.ndarray], float]:
    """The seconds the library calls of tick k take on their own, at the run's state of tick k."""
    clock = time.perf_counter
    if isinstance(plant, MujocoPlant):
        model, twin = plant.model, mujoco.MjData(plant.model)
        twin.qpos[:], twin.qvel[:] = trace.q[0], trace.dq[0]
        mujoco.mj_forward(model, twin)

        def mj_steps(k: int, tau: np.ndarray) -> float:
            twin.qfrc_applied[:] = tau
            start = clock()
            mujoco.mj_step(model, twin, nstep=plant.substeps)
            return clock() - start
        return mj_steps
    model = plant.robot.model
    data = model.createData()

    def aba_calls(k: int, tau: np.ndarray) -> float:
        q, dq = trace.q[k], trace.dq[k]
        start = clock()
        for _ in range(RK4_ABA_CALLS):
            pin.aba(model, data, q, dq, tau)
        return clock() - start
    return aba_calls


def _percentiles(per_tick_s: np.ndarray) -> dict:
    return {"p50": float(np.percentile(per_tick_s, 50) * 1e6), "p99": float(np.percentile(per_tick_s, 99) * 1e6)}


def plant_tick(scenario_name: str, engine: str = "pinocchio", ticks: int | None = None, repeats: int = 5) -> dict:
    """The plant's tick (`advance`) over the first `ticks` (None: all) of a closed-loop run of
    `scenario_name`, replayed from its torques, and the bare library calls of the same ticks,
    interleaved in one run.

    Pinocchio's baseline is RK4_ABA_CALLS ABA calls at each tick's state; MuJoCo's, `mj_step` with
    the plant's sub-steps on a second MjData given the same torques. Each tick keeps its least
    disturbed time over `repeats` replays; p50 and p99 are over ticks, so p99 is the ticks that need
    more work (a velocity crossing friction's tanh band), not the machine's noise."""
    overrides = [f"plant.drive={engine}"] + ([] if ticks is None else [f"duration={ticks * 1e-3}"])
    scenario = load_scenario(scenario_name, overrides)
    trace = run_inproc(scenario)
    torques = trace.tau_applied + trace.tau_d
    plant_times, bare_times = np.full((2, trace.ticks), np.inf)
    clock = time.perf_counter
    for _ in range(repeats):
        plant = physics_of(scenario, robot_of(scenario), engine)
        bare = _bare_calls(plant, trace)
        for k, tau in enumerate(torques):
            last_start = plant.q
            start = clock()
            plant.advance(tau)
            plant_times[k] = min(plant_times[k], clock() - start)
            bare_times[k] = min(bare_times[k], bare(k, tau))
        if np.abs(last_start - trace.q[-1]).max() > 1e-9:  # else this is not the run's plant
            raise RuntimeError(f"the replayed {engine} plant left the run's trajectory")
    result = {"scenario": scenario_name, "engine": engine, "plant_us": _percentiles(plant_times),
              "plant_bare_us": _percentiles(bare_times)}
    result["ratio"] = result["plant_us"]["p50"] / result["plant_bare_us"]["p50"]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=1000)
    parser.add_argument("--plant-ticks", type=int, default=None, help="plant ticks replayed (default: the whole run)")
    args = parser.parse_args()
    print(f"{'scenario':14} {'method':6} {'tick µs':>9} {'pinocchio µs':>13} {'ratio':>7} {'ticks/1 ms':>11}")
    for scenario, method in [("paper-2link", "PM"), ("paper-panda6", "PM"), ("paper-panda6", "CDL"), ("paper-panda6", "CV")]:
        r = measure(scenario, method, args.ticks)
        print(f"{r['scenario']:14} {r['method']:6} {r['tick_us']:9.1f} {r['pinocchio_us']:13.1f} "
              f"{r['ratio']:7.1f} {r['headroom_at_1kHz']:11.1f}")
    print(f"\n{'plant':22} {'p50 µs':>8} {'p99 µs':>8} {'bare p50':>9} {'bare p99':>9} {'ratio':>6}")
    for engine in ("pinocchio", "mujoco"):
        r = plant_tick("paper-panda6", engine, args.plant_ticks)
        print(f"{'paper-panda6 ' + engine:22} {r['plant_us']['p50']:8.1f} {r['plant_us']['p99']:8.1f} "
              f"{r['plant_bare_us']['p50']:9.1f} {r['plant_bare_us']['p99']:9.1f} {r['ratio']:6.2f}")


if __name__ == "__main__":
    main()
