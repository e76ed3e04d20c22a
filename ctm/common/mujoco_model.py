"""MuJoCo as an independent physics engine: the registry's arms built from the same URDFs, with
the same locked joints and the same model mismatch, and a plant that steps them.

Pinocchio gives the controller its nominal model; a plant on MuJoCo is then a different code base
computing the robot, as a real arm would be. Friction is MuJoCo's own (joint damping and dry
`frictionloss`), not the smoothed Coulomb model of the Pinocchio plant.
"""

from __future__ import annotations

import re

import mujoco
import numpy as np

from ctm.common.robots import describe

# MuJoCo refuses meshes it cannot find and merges fixed links unless told not to.
COMPILER = '<mujoco><compiler discardvisual="true" fusestatic="false"/></mujoco>'


def urdf_for_mujoco(urdf: str) -> str:
    """The URDF without visuals and collisions, with MuJoCo's compiler options."""
    stripped = re.sub(r"<(visual|collision)\b.*?</\1>", "", urdf, flags=re.S)
    return re.sub(r"(<robot\b[^>]*>)", r"\1" + COMPILER, stripped, count=1)


def _lock(spec: mujoco.MjSpec, joint_name: str, angle: float) -> None:
    """Weld a hinge at `angle`: turn its body by it about the joint axis, then drop the joint and
    the constraints that name it (the Panda's second finger mimics the first)."""
    for equality in list(spec.equalities):
        if joint_name in (equality.name1, equality.name2):
            spec.delete(equality)
    joint = spec.joint(joint_name)
    body = joint.parent
    turn = np.zeros(4)
    mujoco.mju_axisAngle2Quat(turn, np.asarray(joint.axis, float), angle)
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, np.asarray(body.quat, float), turn)
    body.quat = quat
    spec.delete(joint)


def _welded_to(body: mujoco.MjsBody) -> list[mujoco.MjsBody]:
    """`body` and the bodies fixed to it without a joint of their own: one rigid link, as Pinocchio merges it."""
    found = [body]
    for child in body.bodies:
        if not child.joints:
            found.extend(_welded_to(child))
    return found


def build_spec(name: str, inertia_scale: np.ndarray | None = None, payload_mass: float = 0.0,
               payload_com: np.ndarray | None = None) -> mujoco.MjSpec:
    d = describe(name)
    spec = mujoco.MjSpec.from_string(urdf_for_mujoco(d.urdf))
    for joint, angle in d.locked.items():
        _lock(spec, joint, angle)
    for joint in spec.joints:  # like the Pinocchio plant: rigid-body dynamics, no joint-limit contacts
        joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    links = [j.parent for j in spec.joints]  # in tree order: one moving link per remaining joint
    for link, scale in zip(links, np.ones(len(links)) if inertia_scale is None else inertia_scale):
        for body in _welded_to(link):
            body.mass *= scale
            body.fullinertia = np.asarray(body.fullinertia) * scale
            body.inertia = np.asarray(body.inertia) * scale
    if payload_mass > 0.0:
        links[-1].add_body(name="payload", pos=np.asarray(payload_com, float), ipos=np.zeros(3), mass=payload_mass,
                           inertia=[1e-13] * 3, explicitinertial=True)  # a point mass, as in Pinocchio
    return spec


def load_mujoco(name: str, **mismatch) -> mujoco.MjModel:
    """The compiled MuJoCo model of a registry robot or URDF path, joints as Pinocchio's `load_robot`."""
    return build_spec(name, **mismatch).compile()


DEFAULT_SUBSTEPS = 4  # MuJoCo's RK4 steps per tick unless the scenario says otherwise


class MujocoPlant:
    """(q, q̇) of a MuJoCo model, advanced one tick with the torque held, by MuJoCo's RK4."""

    def __init__(self, model: mujoco.MjModel, q0: np.ndarray, dq0: np.ndarray, period: float, substeps: int | None,
                 viscous: np.ndarray, coulomb: np.ndarray) -> None:
        substeps = DEFAULT_SUBSTEPS if substeps is None else substeps
        if substeps < 1:
            raise ValueError(f"plant.substeps must be at least 1, got {substeps}")
        self.model = model
        model.opt.timestep = period / substeps
        model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
        model.dof_damping[:] = viscous
        model.dof_frictionloss[:] = coulomb
        self.data = mujoco.MjData(model)
        self.data.qpos[:] = q0
        self.data.qvel[:] = dq0
        mujoco.mj_forward(model, self.data)
        self.substeps = substeps

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos.copy()

    @property
    def dq(self) -> np.ndarray:
        return self.data.qvel.copy()

    def advance(self, tau: np.ndarray) -> None:
        self.data.qfrc_applied[:] = tau
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
