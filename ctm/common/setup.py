"""From a Scenario to the objects that run it: robots, gains, reference, disturbance, sensors.

Everything here is derived, deterministically, from the scenario alone, so a plant and a
controller in different processes (or on different machines) build the same run from the same
file.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ctm.common.ctm import ComputedTorque
from ctm.common.disturbance import disturbance_table
from ctm.common.friction import Friction
from ctm.common.gateway import Gateway, Limits
from ctm.common.methods import Gains, make_estimate
from ctm.common.robots import Robot, load_robot
from ctm.common.scenario import Scenario, ScenarioError, Trajectory, per_joint
from ctm.common.sensors import Encoder, Tachometer
from ctm.common.stability import StabilityReport, check
from ctm.common.trajectory import FourierSeries, Reference

if TYPE_CHECKING:
    from ctm.common.mujoco_model import MujocoPlant
    from ctm.common.plant import RigidBodyPlant


def robot_of(scenario: Scenario) -> Robot:
    try:
        return load_robot(scenario.robot)
    except (ValueError, FileNotFoundError) as err:
        raise ScenarioError(f"robot: {err}") from None


def controller_robot_of(scenario: Scenario, robot: Robot | None = None) -> Robot:
    """The controller's model: the scenario's robot, its bodies those of `control.model` where it names one."""
    robot = robot or robot_of(scenario)
    model = scenario.control.model
    if model is None:
        return robot
    if model.robot != scenario.robot or model.joints != robot.joint_names:
        raise ScenarioError(f"control.model: identified for robot {model.robot} (joints {', '.join(model.joints)}), "
                            f"but the scenario's robot is {scenario.robot} (joints {', '.join(robot.joint_names)})")
    return robot.with_bodies(np.array(model.bodies, dtype=float))


def initial_q(scenario: Scenario, robot: Robot) -> np.ndarray:
    if scenario.initial.q is None:
        return robot.q_home.copy()
    return per_joint(scenario.initial.q, robot.dof, "initial.q")


def gains_of(scenario: Scenario, dof: int) -> Gains:
    c = scenario.control
    base = Gains.from_bandwidths(per_joint(c.wc, dof, "control.wc"), per_joint(c.wo, dof, "control.wo"),
                                 per_joint(c.lpsi, dof, "control.lpsi"))
    explicit = {name: per_joint(getattr(c, name), dof, f"control.{name}")
                for name in ("kp", "kv", "lp", "lv") if getattr(c, name) is not None}
    gamma = None if c.cdl_gamma is None else per_joint(c.cdl_gamma, dof, "control.cdl_gamma")
    gains = Gains(
        kp=explicit.get("kp", base.kp), kv=explicit.get("kv", base.kv),
        lp=explicit.get("lp", base.lp), lv=explicit.get("lv", base.lv),
        lpsi=base.lpsi, fd_cutoff=c.fd_cutoff, cdl_gamma=gamma,
    )
    for name, source in (("kp", "wc"), ("kv", "wc"), ("lp", "wo"), ("lv", "wo")):
        if not np.all(np.isfinite(getattr(gains, name))):  # ω² of a finite but huge ω
            raise ScenarioError(f"control.{source}: {getattr(c, source)} gives {name} = inf: beyond any sampled loop")
    return gains


def stability_of(scenario: Scenario, dof: int) -> StabilityReport:
    gains = gains_of(scenario, dof)
    # Huge gains overflow the poles' exponentials and the Routh bounds: inf there is the report's
    # answer (unstable, or beyond the bound), which it names, not something to warn about.
    with np.errstate(over="ignore"):
        estimate = make_estimate(scenario.control.method, gains, scenario.period, scenario.control.discretisation)
        return check(scenario.control.method, estimate, gains, scenario.period, scenario.delay)


def require_stable(scenario: Scenario, dof: int) -> StabilityReport:
    """The stability report, or a ScenarioError naming each failing joint and figure."""
    report = stability_of(scenario, dof)
    if not report.stable and not scenario.control.allow_unstable:
        raise ScenarioError(
            f"control gains of {scenario.control.method} fail the stability check "
            f"(set control.allow_unstable=true to run anyway):\n  " + "\n  ".join(report.failures())
        )
    return report


def reference_of(scenario: Scenario, robot: Robot) -> Reference:
    tr, dof = scenario.trajectory, robot.dof
    start = initial_q(scenario, robot) if tr.start == "initial" else np.zeros(dof)
    target = (per_joint(tr.target, dof, "trajectory.target") if tr.target is not None
              else start + per_joint(tr.offset, dof, "trajectory.offset"))
    tc = per_joint(tr.time_constant, dof, "trajectory.time_constant")
    return Reference(tr.kind, start, target, tr.duration, tc, fourier_of(tr, dof) if tr.kind == "fourier" else None)


def fourier_of(tr: Trajectory, dof: int) -> FourierSeries:
    """The excitation series of a `fourier` trajectory, or a ScenarioError naming the field."""
    if tr.sine is None or tr.cosine is None:
        raise ScenarioError("trajectory: kind \"fourier\" needs sine and cosine coefficients (`ctm excite` designs them)")
    for name, rows in (("sine", tr.sine), ("cosine", tr.cosine)):
        if len(rows) != dof:
            raise ScenarioError(f"trajectory.{name}: expected {dof} rows (one per joint), got {len(rows)}")
    harmonics = {len(row) for rows in (tr.sine, tr.cosine) for row in rows}
    if len(harmonics) != 1 or 0 in harmonics:
        raise ScenarioError("trajectory.sine, trajectory.cosine: every joint needs the same number (at least 1) "
                            f"of harmonics in both, got {sorted(harmonics)}")
    series = FourierSeries(tr.period, np.array(tr.sine, dtype=float), np.array(tr.cosine, dtype=float))
    dq0, ddq0 = series.start_rates()
    fastest = 2 * np.pi / tr.period * series.sine.shape[1]
    tolerance = 1e-9 * (1.0 + fastest) ** 2 * max(1.0, float(np.abs(series.sine).max()), float(np.abs(series.cosine).max()))
    for name, rate, rule in (("sine", dq0, "Σ_l l·sine[j][l−1] = 0"), ("cosine", ddq0, "Σ_l l²·cosine[j][l−1] = 0")):
        if (moving := np.abs(rate) > tolerance).any():
            raise ScenarioError(f"trajectory.{name}: joint {int(np.argmax(moving)) + 1} does not start at rest "
                                f"({rule})")
    return series


def controller_of(scenario: Scenario, robot: Robot | None = None) -> ComputedTorque:
    """The controller, on the nominal model (or `control.model`); refuses gains that fail the sampled check."""
    robot = controller_robot_of(scenario, robot)
    require_stable(scenario, robot.dof)
    gains = gains_of(scenario, robot.dof)
    estimate = make_estimate(scenario.control.method, gains, scenario.period, scenario.control.discretisation)
    q0 = initial_q(scenario, robot)
    observer_q0 = q0 if scenario.initial.observer == "measured" else np.zeros(robot.dof)
    return ComputedTorque(robot, reference_of(scenario, robot), estimate, gains, q0, observer_q0, scenario.steps,
                          scenario.period, friction_of(scenario))


# [rad/s] the controller's Coulomb compensation is tanh(v̂/ε): identification fits it above this speed only
COMPENSATION_SMOOTHING = 0.05


def friction_of(scenario: Scenario) -> Friction | None:
    """The friction the controller compensates: that of `control.model`, if it names one."""
    model = scenario.control.model
    if model is None:
        return None
    return Friction(np.array(model.viscous, dtype=float), np.array(model.coulomb, dtype=float), COMPENSATION_SMOOTHING)


def _mismatch_of(scenario: Scenario, dof: int) -> dict:
    m = scenario.mismatch
    scale = per_joint(m.inertia_scale, dof, "mismatch.inertia_scale")
    return {"inertia_scale": scale, "payload_mass": m.payload_mass, "payload_com": np.array(m.payload_com)}


def physics_of(scenario: Scenario, nominal: Robot, engine: str) -> RigidBodyPlant | MujocoPlant:
    """The true robot: the nominal model with the scenario's mismatch, on Pinocchio or on MuJoCo."""
    m, dof = scenario.mismatch, nominal.dof
    viscous = per_joint(m.viscous, dof, "mismatch.viscous")
    coulomb = per_joint(m.coulomb, dof, "mismatch.coulomb")
    q0, dq0 = initial_q(scenario, nominal), per_joint(scenario.initial.dq, dof, "initial.dq")
    mismatch = _mismatch_of(scenario, dof)
    if engine == "mujoco":
        from ctm.common.mujoco_model import MujocoPlant, load_mujoco  # only a MuJoCo plant pays for importing it

        model = load_mujoco(scenario.robot, **mismatch)
        return MujocoPlant(model, q0, dq0, scenario.period, scenario.plant.substeps, viscous, coulomb)
    from ctm.common.plant import Friction, RigidBodyPlant  # SciPy's special functions: the simulator's alone

    return RigidBodyPlant(nominal.perturbed(**mismatch), Friction(viscous, coulomb, m.coulomb_smoothing), q0, dq0,
                          scenario.period, scenario.plant.substeps)


def disturbance_of(scenario: Scenario, dof: int) -> np.ndarray:
    d = scenario.disturbance
    return disturbance_table(d.kind, per_joint(d.magnitude, dof, "disturbance.magnitude"), scenario.steps,
                             scenario.period, start=d.start, frequencies=d.frequencies, bandwidth=d.bandwidth,
                             seed=d.seed)


def sensors_of(scenario: Scenario, dof: int) -> tuple[Encoder, Tachometer | None]:
    """The encoder, and a tachometer only where the method reads one (CV)."""
    s = scenario.sensors
    tachometer = None
    if scenario.control.method == "CV":
        tachometer = Tachometer(per_joint(s.tachometer_noise, dof, "sensors.tachometer_noise"), s.seed)
    return Encoder(s.encoder_resolution), tachometer


def gateway_of(scenario: Scenario, nominal: Robot, q0: np.ndarray, drive_limit: np.ndarray) -> Gateway:
    """The gateway of a drive whose own torque limits are `drive_limit`: it holds gravity
    compensation at `q0` (the first measured position) until the first Torque is due."""
    g = scenario.gateway
    limit = np.asarray(drive_limit, dtype=float)
    if g.torque_limit is not None:
        limit = np.minimum(limit, per_joint(g.torque_limit, nominal.dof, "gateway.torque_limit"))
    limits = Limits(limit, g.torque_rate_limit, g.watchdog_misses, g.watchdog_timeout)
    return Gateway(limits, scenario.period, nominal.gravity(q0))


def validate(scenario: Scenario) -> None:
    """Build what the scenario describes once, so that every ScenarioError (a per-joint list of the
    wrong length, gains that fail the stability check …) surfaces before anything starts. The
    drive's own side is checked by `ctm.services.gateway.drives.check`."""
    robot = robot_of(scenario)
    check_size(scenario, robot.dof)
    controller_of(scenario, robot)
    physics_of(scenario, robot, "pinocchio")  # the simulators' fields, whichever drive runs
    sensors_of(scenario, robot.dof)
    for table, field in PER_JOINT_FIELDS:
        if (value := getattr(getattr(scenario, table), field)) is not None:
            per_joint(value, robot.dof, f"{table}.{field}")


# Per-joint fields that the controller's and the plant's builders may not read in every scenario
# (an offset beside a target, a tachometer's noise without CV): each is checked all the same.
PER_JOINT_FIELDS = (("plant", "safe_stiffness"), ("plant", "safe_damping"), ("sensors", "tachometer_noise"),
                    ("gateway", "torque_limit"), ("disturbance", "magnitude"), ("trajectory", "offset"),
                    ("trajectory", "target"), ("trajectory", "time_constant"), ("initial", "q"), ("initial", "dq"),
                    ("mismatch", "inertia_scale"), ("mismatch", "viscous"), ("mismatch", "coulomb"))
LONG_RUN_BYTES = 1e9
BYTES_PER_JOINT_TICK = 80  # what a run holds per joint and tick before tick 0: reference, disturbance, noise


def check_size(scenario: Scenario, dof: int) -> None:
    """Refuse a scenario whose precomputed ticks would not fit in a reasonable memory, unless asked."""
    need = scenario.steps * dof * BYTES_PER_JOINT_TICK
    if need > LONG_RUN_BYTES and not scenario.clock.allow_long:
        raise ScenarioError(f"duration: {scenario.duration:g} s at {scenario.clock.rate:g} Hz is {scenario.steps} ticks, "
                            f"about {need / 1e9:.1f} GB of memory before tick 0 (set clock.allow_long=true to run it)")
