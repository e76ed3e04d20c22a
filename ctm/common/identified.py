"""An identified dynamic model, as `ctm identify` writes it and `control.model` reads it: every body's
ten dynamic parameters and every joint's friction, with the evidence behind them (the base parameters
and their standard deviations, the fit on data the identification did not use)."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path
from typing import Annotated

import msgspec
from msgspec import Meta

_BIG = sys.float_info.max
Finite = Annotated[float, Meta(ge=-_BIG, le=_BIG)]
NonNegative = Annotated[float, Meta(ge=0.0, le=_BIG)]
Parameters = Annotated[list[Finite], Meta(min_length=10, max_length=10)]


class ModelError(ValueError):
    """A model file that cannot be used; the message names the file and the problem."""


class _Spec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, frozen=True):
    pass


class BaseParameter(_Spec):
    name: str  # joint.parameter; a trailing + marks one that carries a combination of dependent ones
    value: Finite
    std: NonNegative


class JointFit(_Spec):
    joint: str
    rms: NonNegative  # torque residual [N·m]
    percent: NonNegative  # of the joint's torque RMS


class IdentifiedModel(_Spec):
    robot: str  # the robot (registry name or URDF) whose kinematics the parameters belong to
    joints: list[str]
    # per joint, its body's (m, m·c_x, m·c_y, m·c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz) in the joint's frame,
    # the inertia about the frame's origin (Pinocchio's dynamic parameters) [kg, kg·m, kg·m²]
    bodies: list[Parameters]
    viscous: list[NonNegative]  # [N·m·s/rad]
    coulomb: list[NonNegative]  # [N·m]
    source: str = ""  # the run id of the log it was identified from
    condition: NonNegative = 0.0  # of the column-normalised base regressor
    base: list[BaseParameter] = []
    held_out: list[JointFit] = []


def read_model(path: Path) -> IdentifiedModel:
    """The model in a TOML file, or a ModelError naming the file and what is wrong."""
    try:
        table = tomllib.loads(Path(path).read_text())
    except OSError as err:
        raise ModelError(f"{path}: {err.strerror or err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ModelError(f"{path}: not valid TOML: {err}") from None
    except UnicodeDecodeError:
        raise ModelError(f"{path}: not UTF-8 text (a model file is TOML)") from None
    except ValueError as err:  # a name no file can have: a NUL in it
        raise ModelError(f"{str(path)!r} is not a file name: {err}") from None
    return model_of(table, str(path))


def model_of(table: dict, source: str) -> IdentifiedModel:
    try:
        model = msgspec.convert(table, IdentifiedModel)
    except msgspec.ValidationError as err:
        raise ModelError(f"{source}: {err}") from None
    sizes = {len(model.joints), len(model.bodies), len(model.viscous), len(model.coulomb)}
    if len(sizes) != 1:
        raise ModelError(f"{source}: joints, bodies, viscous and coulomb must have one entry per joint")
    return model


class IdentifiedPayload(_Spec):
    """What a tool or gripper adds to the last body, as `ctm identify WITH --without BARE` writes it."""

    robot: str
    frame: str  # the last joint, in whose frame (its child link's) everything is given
    mass: Finite  # [kg]
    mass_std: NonNegative
    com: Annotated[list[Finite], Meta(min_length=3, max_length=3)]  # [m]
    com_std: Annotated[list[NonNegative], Meta(min_length=3, max_length=3)]
    # (I_xx, I_xy, I_yy, I_xz, I_yz, I_zz) about the COM, axes of the frame [kg·m²]
    inertia: Annotated[list[Finite], Meta(min_length=6, max_length=6)]
    inertia_std: Annotated[list[NonNegative], Meta(min_length=6, max_length=6)]
    parameters: Parameters  # the same as a model's body: (m, m·c, inertia about the frame's origin)
    parameters_std: Annotated[list[NonNegative], Meta(min_length=10, max_length=10)]
    chi2: NonNegative  # of the difference the payload leaves unexplained, per degree of freedom
    source: str = ""  # the run ids: with, without


def write_model(model: IdentifiedModel | IdentifiedPayload, path: Path, header: str = "") -> None:
    import msgspec.toml  # tomli-w: only where a model is written

    comment = "".join(f"# {line}\n" for line in header.splitlines())
    Path(path).write_bytes(comment.encode() + msgspec.toml.encode(model))
