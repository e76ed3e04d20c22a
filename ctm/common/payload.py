"""A payload's inertial parameters from two identifications of one arm: a run without it and a run with it.

The last body's mass is not a base parameter (for a revolute last joint it is regrouped into the
previous bodies' parameters), so one identification cannot tell a payload from the arm. A payload
changes only the last body's ten standard parameters π_L, and the base parameters are linear in
them through the kinematics alone: θ_b = K π, so

    θ_with − θ_without = K_L Δπ_L,

with K_L the base-parameter projection's columns of the last body. K_L has full column rank where
the arm's joints span every direction of motion of the last body (panda6: rank 10, its mass column
orthogonal to the other nine: the mass enters the regrouped parameters of joints 1, 3–6 through the
link lengths and offsets, which are known), so all ten are identifiable from the difference even
though the last body's own mass is not.

The difference is solved by generalised least squares with the sum of the two fits' covariances.
Only the rigid-body base parameters enter: friction may change with the load (a gearbox's Coulomb
friction does), so its difference is not taken as zero, and marginalising it keeps its correlation
with the rigid-body parameters from biasing the payload.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg

from ctm.common.identification import BODY, PARAMETERS, BaseFit, IdentificationError, physically_valid

MIN_SIGNIFICANCE = 3.0  # the mass must exceed this many standard deviations to be a payload
QUANTITIES = ("m", "cx", "cy", "cz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")  # mass, COM, inertia about the COM


def payload_map(fit: BaseFit, dof: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, K_L): the rigid-body base parameters among `fit`'s, and the map from the last body's ten
    standard parameters to them."""
    rows = np.flatnonzero(fit.base.independent < BODY * dof)
    k = fit.base.projection()
    return rows, k[np.ix_(rows, np.arange(BODY * (dof - 1), BODY * dof))]


def undetermined(k_last: np.ndarray) -> list[str]:
    """The payload parameters that a difference of base parameters leaves open: those with a share in K_L's
    null space."""
    _, singular, vt = np.linalg.svd(k_last)
    null = vt[int(np.sum(singular > 1e-9 * singular[0])):]
    return [name for name, share in zip(PARAMETERS, np.linalg.norm(null, axis=0)) if share > 1e-6]


def about_com(p: np.ndarray) -> np.ndarray:
    """(m, c, inertia about the COM) of dynamic parameters (m, m·c, inertia about the frame's origin)."""
    m, c = p[0], p[1:4] / p[0]
    xx, xy, yy, xz, yz, zz = p[4:]
    origin = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    com = origin - m * (c @ c * np.eye(3) - np.outer(c, c))
    return np.array([m, *c, com[0, 0], com[0, 1], com[1, 1], com[0, 2], com[1, 2], com[2, 2]])


def _propagated(p: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """The covariance of `about_com(p)`, to first order (central differences)."""
    steps = 1e-6 * np.maximum(np.abs(p), np.sqrt(np.diag(covariance)) + 1e-12)
    jacobian = np.column_stack([(about_com(p + s * e) - about_com(p - s * e)) / (2 * s)
                                for s, e in zip(steps, np.eye(p.size))])
    return jacobian @ covariance @ jacobian.T


@dataclass(frozen=True)
class Payload:
    parameters: np.ndarray  # (m, m·c, inertia about the last joint's frame origin): Pinocchio's order
    covariance: np.ndarray
    derived: np.ndarray  # (m, c, inertia about the COM), QUANTITIES
    derived_std: np.ndarray
    chi2: float  # of the difference's residual per degree of freedom: ≈ 1 where a payload explains it all

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    @property
    def physically_valid(self) -> bool:
        return physically_valid(self.parameters)


def identify_payload(loaded: BaseFit, bare: BaseFit, dof: int) -> Payload:
    """The payload that makes `loaded` (a run with it) differ from `bare` (the same arm without it), or an
    IdentificationError saying why the two do not give one."""
    if not np.array_equal(loaded.base.independent, bare.base.independent):
        raise IdentificationError("the two identifications have different base parameters: not the same kinematics")
    rows, k_last = payload_map(loaded, dof)
    difference = (loaded.theta - bare.theta)[rows]
    covariance = (loaded.covariance + bare.covariance)[np.ix_(rows, rows)]
    try:
        whitened = linalg.cholesky(covariance, lower=True)
    except linalg.LinAlgError:
        raise IdentificationError("the two fits' covariance is singular (torques without any noise leave no residual "
                                  "to weigh their difference by)") from None
    a = linalg.solve_triangular(whitened, k_last, lower=True)
    b = linalg.solve_triangular(whitened, difference, lower=True)
    if unseen := undetermined(k_last):
        raise IdentificationError(f"the difference of two runs of this arm cannot determine the payload's "
                                  f"{', '.join(unseen)}: its joints do not move the last body in every direction")
    parameters = np.linalg.lstsq(a, b, rcond=None)[0]
    information_inverse = linalg.inv(a.T @ a)
    residual = a @ parameters - b
    chi2 = float(residual @ residual / max(rows.size - BODY, 1))
    mass, mass_std = parameters[0], float(np.sqrt(information_inverse[0, 0]))
    if mass < -MIN_SIGNIFICANCE * mass_std:
        raise IdentificationError(f"the run without the payload is the heavier by {-mass:.4g} ± {mass_std:.2g} kg: "
                                  "are the two logs swapped?")
    if not mass > MIN_SIGNIFICANCE * mass_std:
        raise IdentificationError(
            f"the two runs differ by no payload the data can see: its mass comes out {mass:.4g} ± {mass_std:.2g} kg, "
            f"not above {MIN_SIGNIFICANCE:g} standard deviations (are both logs of the arm without it?)")
    derived_covariance = _propagated(parameters, information_inverse)
    return Payload(parameters, information_inverse, about_com(parameters),
                   np.sqrt(np.maximum(np.diag(derived_covariance), 0.0)), chi2)
