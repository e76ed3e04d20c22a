"""Robot models: a registry of named arms, with the rigid-body dynamics Pinocchio computes for them.

`two-link` is the planar arm of the paper's simulation (Section V-A), built as a URDF from the
physical parameters in the reading notes; `panda` is the Franka Emika Panda of example-robot-data
with its fingers locked; `panda6` is the bare Panda arm (no hand) with joint 2 locked, the 6-link robot of the paper's
experiment: its Table II masses are the Panda's link masses with links 1 and 2 merged. Any other
name is read as the path of a URDF file.
"""

from __future__ import annotations

import copy
import importlib.metadata
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

GRAVITY = 9.81


@dataclass(frozen=True)
class TwoLinkParameters:
    """Physical parameters of the planar 2R arm; angles are measured from the downward vertical."""

    m1: float = 0.5
    m2: float = 0.2
    l1: float = 0.2032
    lc1: float = 0.0792
    lc2: float = 0.0386
    i1: float = 0.04695  # about an axis through the centre of mass, parallel to the joint axis
    i2: float = 0.01236
    g: float = GRAVITY

    def theta(self) -> np.ndarray:
        """The paper's lumped parameters θ1..θ5."""
        return np.array([
            self.m1 * self.lc1**2 + self.m2 * (self.l1**2 + self.lc2**2) + self.i1 + self.i2,
            self.m2 * self.lc2**2 + self.i2,
            self.m2 * self.l1 * self.lc2,
            self.m2 * self.lc2 * self.g,
            (self.m1 * self.lc1 + self.m2 * self.l1) * self.g,
        ])


def two_link_urdf(p: TwoLinkParameters = TwoLinkParameters(), torque_limit: float = 50.0) -> str:
    """A URDF of the planar arm: joints about y, links hanging along −z at q = 0."""

    def link(name: str, mass: float, lc: float, inertia: float) -> str:
        return (
            f'<link name="{name}"><inertial><origin xyz="0 0 {-lc}"/><mass value="{mass}"/>'
            f'<inertia ixx="{inertia}" iyy="{inertia}" izz="{inertia}" ixy="0" ixz="0" iyz="0"/>'
            f"</inertial></link>"
        )

    def joint(name: str, parent: str, child: str, z: float) -> str:
        return (
            f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="0 0 {z}"/><axis xyz="0 1 0"/>'
            f'<limit effort="{torque_limit}" lower="-6.3" upper="6.3" velocity="20"/></joint>'
        )

    return (
        '<?xml version="1.0"?><robot name="two_link"><link name="base"/>'
        + link("link1", p.m1, p.lc1, p.i1)
        + link("link2", p.m2, p.lc2, p.i2)
        + joint("joint1", "base", "link1", 0.0)
        + joint("joint2", "link1", "link2", -p.l1)
        + "</robot>"
    )


def panda_urdf_path() -> Path:
    """The Panda URDF shipped inside the example-robot-data wheel (version 6 has no loader module)."""
    dist = importlib.metadata.distribution("example-robot-data")
    path = Path(str(dist.locate_file(
        "cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf"
    )))
    if not path.is_file():
        raise FileNotFoundError(f"example-robot-data is installed but has no Panda URDF at {path}")
    return path


@dataclass
class Robot:
    """A rigid-body model and the few dynamics queries the controller and the plant need."""

    name: str
    model: pin.Model
    q_home: np.ndarray

    def __post_init__(self) -> None:
        self.data = self.model.createData()
        self._lower = np.tril_indices(self.model.nv, -1)

    @property
    def dof(self) -> int:
        return self.model.nv

    @property
    def joint_names(self) -> list[str]:
        return [str(n) for n in self.model.names[1:]]

    @property
    def torque_limit(self) -> np.ndarray:
        return np.array(self.model.effortLimit, dtype=float)

    def mass(self, q: np.ndarray) -> np.ndarray:
        """M(q), symmetric (CRBA fills only the upper triangle)."""
        m = pin.crba(self.model, self.data, q).copy()
        m[self._lower] = m.T[self._lower]
        return m

    def nonlinear(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """V(q, v) + G(q): Coriolis, centrifugal and gravity torques."""
        return pin.nonLinearEffects(self.model, self.data, q, v).copy()

    def inverse_dynamics(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """M(q) a + V(q, v) + G(q), by the recursive Newton–Euler algorithm: one call for the torque."""
        return pin.rnea(self.model, self.data, q, v, a).copy()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def forward_dynamics(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """q̈ from the articulated-body algorithm."""
        return pin.aba(self.model, self.data, q, v, tau).copy()

    def perturbed(self, inertia_scale: np.ndarray, payload_mass: float, payload_com: np.ndarray) -> Robot:
        """The same arm with every body's mass and inertia scaled per link and a point payload on the last link."""
        model = copy.deepcopy(self.model)
        for i, scale in enumerate(inertia_scale, start=1):
            body = model.inertias[i]
            model.inertias[i] = pin.Inertia(body.mass * scale, body.lever, body.inertia * scale)
        if payload_mass > 0.0:
            last = model.njoints - 1
            model.inertias[last] = model.inertias[last] + pin.Inertia(
                payload_mass, np.asarray(payload_com, dtype=float), np.zeros((3, 3))
            )
        return Robot(self.name, model, self.q_home.copy())


    def with_bodies(self, parameters: np.ndarray) -> Robot:
        """The same kinematics with every body's dynamic parameters replaced (one row of Pinocchio's ten per joint)."""
        model = copy.deepcopy(self.model)
        for i, row in enumerate(parameters, start=1):
            model.inertias[i] = pin.Inertia.FromDynamicParameters(np.asarray(row, dtype=float))
        return Robot(self.name, model, self.q_home.copy())


# The Panda's usual ready pose. panda6 locks joint 2 at its −π/4 there: locked at 0, joints 1 and 3
# would be coaxial and the 6-link arm kinematically degenerate.
PANDA_HOME = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])
PANDA6_HOME = np.delete(PANDA_HOME, 1)
FINGERS = ["panda_finger_joint1", "panda_finger_joint2"]


def _without_hand(urdf: str) -> str:
    """The Panda URDF with the hand and fingers removed: the bare arm of the paper's Table II."""
    root = ET.fromstring(urdf)
    hand = {"panda_hand", "panda_hand_tcp", "panda_leftfinger", "panda_rightfinger"}
    for element in list(root):
        child = element.find("child")
        if (element.tag == "link" and element.get("name") in hand) or (
            element.tag == "joint" and child is not None and child.get("link") in hand
        ):
            root.remove(element)
    return ET.tostring(root, encoding="unicode")


@dataclass(frozen=True)
class Description:
    """What every engine builds a robot from: the URDF, the joints locked (at which angle), the home pose."""

    name: str
    urdf: str
    locked: dict[str, float]
    home: np.ndarray | None  # None: the model's neutral configuration


def describe(name: str) -> Description:
    """The registry entry `name` (`two-link`, `panda`, `panda6`), or a URDF file's path."""
    if name == "two-link":
        return Description(name, two_link_urdf(), {}, np.zeros(2))
    if name in ("panda", "panda6"):
        urdf = panda_urdf_path().read_text()
        if name == "panda":
            return Description(name, urdf, dict.fromkeys(FINGERS, 0.0), PANDA_HOME.copy())
        return Description(name, _without_hand(urdf), {"panda_joint2": float(PANDA_HOME[1])}, PANDA6_HOME.copy())
    path = Path(name)
    if path.suffix == ".urdf" and path.is_file():
        return Description(path.stem, path.read_text(), {}, None)
    raise ValueError(f"unknown robot {name!r}: use one of {', '.join(ROBOTS)} or the path of a .urdf file")


def load_robot(name: str) -> Robot:
    """A robot by registry name or by URDF path, as a Pinocchio model with its locked joints fixed."""
    d = describe(name)
    try:
        model = pin.buildModelFromXML(d.urdf)
    except (RuntimeError, ValueError) as err:  # Pinocchio's parser says what it could not read
        raise ValueError(f"{name}: not a URDF Pinocchio can read: {err}") from None
    if d.locked:
        q_ref = pin.neutral(model)
        for joint, angle in d.locked.items():
            q_ref[model.joints[model.getJointId(joint)].idx_q] = angle
        model = pin.buildReducedModel(model, [model.getJointId(j) for j in d.locked], q_ref)
    if model.nv == 0:
        raise ValueError(f"{name}: the URDF has no movable joint")
    if model.nq != model.nv:
        raise ValueError(f"{name}: only revolute and prismatic joints are supported (the URDF has "
                         f"{model.nq} position and {model.nv} velocity coordinates)")
    return Robot(d.name, model, pin.neutral(model) if d.home is None else d.home)


ROBOTS = ("two-link", "panda", "panda6")
