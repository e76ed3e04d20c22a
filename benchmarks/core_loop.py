"""Cost of one 1 kHz tick of the computing core, against the bare Pinocchio calls it makes.

The controller's tick needs CRBA + nonLinearEffects; the plant's tick needs 4 RK4 stages × the
sub-steps of forward dynamics (ABA). The baseline is exactly those Pinocchio calls, timed in the
same run, so the ratio says how much the Python around them costs on this machine, whatever
else the machine is doing. Usage: python benchmarks/core_loop.py [--ticks N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pinocchio as pin

from common.loop import ControllerSide, DelayLine, PlantSide
from common.scenario import load_scenario
from common.setup import robot_of
from services.gateway.drives import open_drive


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
    substeps = scenario.plant.substeps

    def bare_ticks() -> None:
        for _ in range(ticks):
            pin.crba(model, data, q)
            pin.nonLinearEffects(model, data, q, v)
            for _ in range(4 * substeps):
                pin.aba(model, data, q, v, tau)

    bare = best_of(3, bare_ticks) / ticks
    return {"scenario": scenario_name, "method": method, "tick_us": loop * 1e6, "pinocchio_us": bare * 1e6,
            "ratio": loop / bare, "headroom_at_1kHz": 1e-3 / loop}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=1000)
    args = parser.parse_args()
    print(f"{'scenario':14} {'method':6} {'tick µs':>9} {'pinocchio µs':>13} {'ratio':>7} {'ticks/1 ms':>11}")
    for scenario, method in [("paper-2link", "PM"), ("paper-panda6", "PM"), ("paper-panda6", "CDL"), ("paper-panda6", "CV")]:
        r = measure(scenario, method, args.ticks)
        print(f"{r['scenario']:14} {r['method']:6} {r['tick_us']:9.1f} {r['pinocchio_us']:13.1f} "
              f"{r['ratio']:7.1f} {r['headroom_at_1kHz']:11.1f}")


if __name__ == "__main__":
    main()
