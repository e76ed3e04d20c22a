"""MuJoCo models of the registry's URDF arms: an independent physics engine to check Pinocchio
against, and the ground for a MuJoCo plant behind the gateway contract."""

from __future__ import annotations

import re

import mujoco

from common.robots import panda_urdf_path, two_link_urdf

# MuJoCo refuses meshes it cannot find and merges fixed links unless told not to.
COMPILER = '<mujoco><compiler discardvisual="true" fusestatic="false"/></mujoco>'


def urdf_for_mujoco(urdf: str) -> str:
    """The URDF without visuals and collisions, with MuJoCo's compiler options."""
    stripped = re.sub(r"<(visual|collision)\b.*?</\1>", "", urdf, flags=re.S)
    return re.sub(r"(<robot\b[^>]*>)", r"\1" + COMPILER, stripped, count=1)


def load_mujoco(name: str) -> mujoco.MjModel:
    """`two-link`, `panda` (with its finger joints as separate DoFs), or a URDF path."""
    if name == "two-link":
        urdf = two_link_urdf()
    elif name == "panda":
        urdf = panda_urdf_path().read_text()
    elif name.endswith(".urdf"):
        with open(name) as f:
            urdf = f.read()
    else:
        raise ValueError(f"no MuJoCo model for {name!r}: use two-link, panda or a .urdf path")
    return mujoco.MjModel.from_xml_string(urdf_for_mujoco(urdf))
