"""Identification of an arm's dynamics from a recorded run: measured positions and applied torques in,
base parameters (with standard deviations), a physically consistent full model and its fit out.

The model is linear in its parameters (Gautier & Khalil):

    τ = Y(q, q̇, q̈) π + F_v q̇ + F_c sign(q̇)

with Y Pinocchio's joint-torque regressor and π every body's ten dynamic parameters
(m, m·c, the rotational inertia about the joint frame's origin: Pinocchio's `toDynamicParameters`
order), plus a viscous and a Coulomb coefficient per joint. Not all of them act on the torques:
the base parameters are the independent columns of Y found by QR with column pivoting on random
samples, each absorbing a linear combination of the dependent ones (θ_b = π_I + β π_D).

There is no velocity sensor, but offline the positions can be differentiated non-causally: a
Butterworth low-pass run forwards and backwards (no phase lag) and central differences give q, q̇,
q̈; the torques and the Coulomb columns go through the same filter (parallel filtering), so that
every term of the equation sees the same band. The base parameters
come from weighted least squares (each joint's rows weighted by the inverse of its residual's
standard deviation in an ordinary fit), their standard deviations from the covariance of that fit.

The controller needs full parameters, not base ones: these are fitted to the base parameters
(weighted by their standard deviations), the directions the data cannot see drawn towards the
nominal model, over a log-Cholesky factor of every body's pseudo-inertia, so that every mass is
positive and every inertia tensor physically valid (triangle inequalities included) by
construction (Rucker & Wensing 2022); friction coefficients are kept non-negative.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy import linalg

from ctm.common.robots import Robot

PARAMETERS = ("m", "mx", "my", "mz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")
BODY = len(PARAMETERS)
CUTOFF = 10.0  # the zero-phase low-pass [Hz]: far above an excitation's harmonics, far below the encoder's steps
ORDER = 4  # its order
EDGE = 2.0  # periods of the cut-off dropped at either end: where the filter has not settled
MIN_SPEED = 0.05  # [rad/s] a joint's rows enter the regression (and its fit) only while it moves faster
STRIDE = 10  # every this many ticks enter the regression: neighbouring filtered samples carry no new information
MAX_CONDITION = 2000.0  # of the column-normalised base regressor: beyond, a parameter is not excited enough
PRIOR_WEIGHT = 1e-3  # of the nominal model in the full fit: it decides only what the data cannot see
MAX_EVALUATIONS = 200  # of the consistent fit
LOG_BOUND = 30.0  # on the log-Cholesky diagonal: e^±30 is far beyond any body's √(moment)
LENGTH = 0.1  # [m] the scale of first and second moments against the mass, for the prior's units


class IdentificationError(ValueError):
    """A log that cannot be identified from; the message names the joint or the field."""


def regressor(robot: Robot, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
    """The rows of τ = Y [π; F_v; F_c] for every sample, sample by sample: shape (samples·dof, 12·dof)."""
    dof = robot.dof
    rows = np.empty((q.shape[0], dof, (BODY + 2) * dof))
    for i in range(q.shape[0]):
        rows[i, :, : BODY * dof] = pin.computeJointTorqueRegressor(robot.model, robot.data, q[i], dq[i], ddq[i])
    diagonal = np.arange(dof)
    rows[:, :, BODY * dof:] = 0.0
    rows[:, diagonal, BODY * dof + diagonal] = dq
    rows[:, diagonal, (BODY + 1) * dof + diagonal] = np.sign(dq)
    return rows.reshape(-1, rows.shape[2])


def parameter_names(robot: Robot) -> list[tuple[str, str]]:
    """(joint, parameter) of every column of `regressor`: a body's by the joint that moves it."""
    joints = robot.joint_names
    return ([(joint, name) for joint in joints for name in PARAMETERS] + [(joint, "viscous") for joint in joints]
            + [(joint, "coulomb") for joint in joints])


def nominal_parameters(robot: Robot) -> np.ndarray:
    """The full parameter vector of a robot model, with no friction."""
    bodies = [robot.model.inertias[i].toDynamicParameters() for i in range(1, robot.model.njoints)]
    return np.concatenate([*bodies, np.zeros(2 * robot.dof)])


def inertia_ratio(controller: Robot, arm: Robot, samples: int = 64, seed: int = 0) -> tuple[float, float]:
    """The range of β = M⁻¹M̂ (the eigenvalues of the arm's inverse mass matrix times the controller's) over
    random configurations within the joint limits: the inertia error a gain set must stand (1: exact)."""
    rng = np.random.default_rng(seed)
    lower = np.maximum(arm.model.lowerPositionLimit, -np.pi)
    upper = np.minimum(arm.model.upperPositionLimit, np.pi)
    found = [linalg.eigh(controller.mass(q), arm.mass(q), eigvals_only=True)
             for q in rng.uniform(lower, upper, (samples, arm.dof))]
    return float(np.min(found)), float(np.max(found))


@dataclass(frozen=True)
class BaseParameters:
    """θ_b = π[independent] + β π[dependent]."""

    independent: np.ndarray
    dependent: np.ndarray
    beta: np.ndarray
    size: int  # of the full vector

    def projection(self) -> np.ndarray:
        """K with θ_b = K π."""
        k = np.zeros((self.independent.size, self.size))
        k[np.arange(self.independent.size), self.independent] = 1.0
        k[:, self.dependent] = self.beta
        return k

    def names(self, robot: Robot) -> list[str]:
        every = parameter_names(robot)
        grouped = np.abs(self.beta).max(axis=1, initial=0.0) > 1e-9
        return [f"{every[c][0]}.{every[c][1]}" + ("+" if g else "") for c, g in zip(self.independent, grouped)]


def base_parameters(robot: Robot, samples: int = 100, seed: int = 0, tolerance: float = 1e-8) -> BaseParameters:
    """The base parameters of a robot's kinematics, from its regressor at random states."""
    rng = np.random.default_rng(seed)
    dof = robot.dof
    lower = np.maximum(robot.model.lowerPositionLimit, -np.pi)
    upper = np.minimum(robot.model.upperPositionLimit, np.pi)
    q = rng.uniform(lower, upper, (samples, dof))
    y = regressor(robot, q, rng.normal(size=(samples, dof)), rng.normal(size=(samples, dof)))
    _, r, order = linalg.qr(y, mode="economic", pivoting=True)
    diagonal = np.abs(np.diag(r))
    rank = int(np.sum(diagonal > tolerance * diagonal[0]))
    beta = linalg.solve_triangular(r[:rank, :rank], r[:rank, rank:])
    beta[np.abs(beta) < 1e-10] = 0.0
    first = np.argsort(order[:rank])  # independent columns in the regressor's own order
    return BaseParameters(order[:rank][first], order[rank:], beta[first], y.shape[1])


@dataclass(frozen=True)
class Samples:
    """What a run gives identification: per tick the time, the measured q, and the torque applied at that
    instant (shape (ticks, joints))."""

    t: np.ndarray
    q: np.ndarray
    tau: np.ndarray


def samples_of(t: np.ndarray, q: np.ndarray, applied: np.ndarray | None) -> Samples:
    """Samples from a run's ticks: `applied[k]` is the torque the drive applied over [t_{k−1}, t_k)
    (State.applied, NaN where the drive could not say). The torque at t_k is the mean of the two
    intervals around it; the longest stretch with every torque known is kept."""
    if applied is None or not np.isfinite(applied).any():
        raise IdentificationError("the log has no applied torques (State.applied is empty): the drive did not say "
                                  "what it applied, and commanded torques are not what moved the arm")
    at = 0.5 * (applied[:-1] + applied[1:])  # at t_0 … t_{n−2}
    known = np.isfinite(at).all(axis=1)
    edges = np.flatnonzero(np.diff(np.concatenate(([0], known.astype(int), [0]))))
    starts, ends = edges[::2], edges[1::2]
    longest = int(np.argmax(ends - starts))
    span = slice(starts[longest], ends[longest])
    return Samples(t[span], q[span], at[span])


@dataclass(frozen=True)
class Filtered:
    """The samples through one zero-phase low-pass L: L(q), its derivatives (= L(q̇), L(q̈): differentiation
    commutes with L) and L(τ), so that both sides of the equation see the same band."""

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    tau: np.ndarray

    def rows(self, robot: Robot) -> Rows:
        """The regression's rows: those of a joint moving faster than MIN_SPEED. Around a reversal,
        friction is neither sign(q̇) nor what the filter makes of its step (nor, on a real arm, free of
        stiction); the rows of the joints that move still hold every parameter."""
        moving = (np.abs(self.dq) > MIN_SPEED).ravel()
        joint = np.tile(np.arange(robot.dof), self.q.shape[0])
        return Rows(regressor(robot, self.q, self.dq, self.ddq)[moving], self.tau.ravel()[moving], joint[moving],
                    robot.dof)


@dataclass(frozen=True)
class Rows:
    """Rows of τ = Y π, each of one joint."""

    y: np.ndarray
    tau: np.ndarray
    joint: np.ndarray
    dof: int

    def columns(self, chosen: np.ndarray) -> Rows:
        return Rows(self.y[:, chosen], self.tau, self.joint, self.dof)

    def per_joint(self, values: np.ndarray) -> np.ndarray:
        """The RMS of `values` (one per row) over each joint's rows."""
        counts = np.maximum(np.bincount(self.joint, minlength=self.dof), 1)
        return np.sqrt(np.bincount(self.joint, values**2, minlength=self.dof) / counts)


def zero_phase(samples: Samples, period: float, cutoff: float = CUTOFF, stride: int = STRIDE) -> Filtered:
    """The samples through a Butterworth filter run forwards and backwards (no phase lag), its settling
    at either edge dropped, every `stride`-th tick kept."""
    edge = int(round(EDGE / cutoff / period))
    if samples.t.size < 4 * edge:
        raise IdentificationError(f"the log is too short: {samples.t.size} ticks with applied torques, "
                                  f"identification needs at least {4 * edge} ({4 * EDGE / cutoff:g} s)")
    if not cutoff < 0.5 / period:
        raise IdentificationError(f"the filter's cut-off {cutoff:g} Hz must be below the log's Nyquist frequency "
                                  f"{0.5 / period:g} Hz")
    sos = _low_pass(period, cutoff)
    q = _zero_phase(sos, samples.q)
    dq = np.gradient(q, period, axis=0)
    keep = slice(edge, -edge, stride)
    return Filtered(q[keep], dq[keep], np.gradient(dq, period, axis=0)[keep],
                    _zero_phase(sos, samples.tau)[keep])


def _low_pass(period: float, cutoff: float) -> np.ndarray:
    from scipy import signal  # here, not above: importing it (and scipy.stats) costs every `ctm` command 0.7 s

    return signal.butter(ORDER, cutoff, fs=1.0 / period, output="sos")


def _zero_phase(sos: np.ndarray, x: np.ndarray) -> np.ndarray:
    """`x` filtered forwards and backwards along its time axis (the first)."""
    from scipy import signal

    return signal.sosfiltfilt(sos, x, axis=0)


def zero_phase_velocity(q: np.ndarray, period: float, cutoff: float = CUTOFF) -> np.ndarray:
    """q̇ of measured positions, offline: the zero-phase low-pass, then central differences."""
    return np.gradient(_zero_phase(_low_pass(period, cutoff), q), period, axis=0)


@dataclass(frozen=True)
class Fit:
    """Torque residual per joint: RMS [N·m] and in % of the torque's RMS."""

    rms: np.ndarray
    percent: np.ndarray


def fit_of(rows: Rows, parameters: np.ndarray) -> Fit:
    rms = rows.per_joint(rows.y @ parameters - rows.tau)
    return Fit(rms, 100.0 * rms / np.maximum(rows.per_joint(rows.tau), 1e-12))


@dataclass(frozen=True)
class Identification:
    base: BaseParameters
    names: list[str]
    theta: np.ndarray  # base parameters
    std: np.ndarray  # their standard deviations
    condition: float  # of the column-normalised, weighted base regressor of the training part
    sigma: np.ndarray  # per joint: the residual's standard deviation in the ordinary fit [N·m]
    full: np.ndarray  # physically consistent full parameters, friction included
    training: Fit
    held_out: Fit  # of the base parameters
    held_out_full: Fit  # of the full, consistent model (what a controller runs on)


@dataclass(frozen=True)
class BaseFit:
    """The base parameters by weighted least squares, with their covariance."""

    base: BaseParameters
    names: list[str]
    theta: np.ndarray
    covariance: np.ndarray
    sigma: np.ndarray  # per joint: the residual's standard deviation in the ordinary fit [N·m]
    condition: float  # of the column-normalised, weighted base regressor

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))


def check_excitation(y: np.ndarray, names: list[str], max_condition: float) -> float:
    """The condition number of the column-normalised regressor, or an IdentificationError naming the
    parameter (and so its joint) that the data excites least."""
    norms = np.linalg.norm(y, axis=0)
    if (flat := norms < 1e-9 * norms.max()).any():
        raise IdentificationError(f"the log does not excite {names[int(np.argmax(flat))]} at all (its regressor "
                                  "column is zero: the joint does not move, or never reverses)")
    _, s, vt = np.linalg.svd(y / norms, full_matrices=False)
    condition = float(s[0] / s[-1])
    if condition > max_condition:
        worst = int(np.argmax(np.abs(vt[-1])))
        raise IdentificationError(
            f"the log does not excite {names[worst]} enough: the normalised base regressor's condition number is "
            f"{condition:.3g} (at most {max_condition:g}); record a run with an excitation reference (trajectory.kind "
            "= \"fourier\", `ctm excite`)")
    return condition


def weighted_fit(rows: Rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(θ, cov(θ), σ per joint): ordinary least squares for each joint's residual σ_j, then least squares
    with each joint's rows weighted by 1/σ_j."""
    ordinary = np.linalg.lstsq(rows.y, rows.tau, rcond=None)[0]
    sigma = np.maximum(rows.per_joint(rows.y @ ordinary - rows.tau), 1e-9)
    weights = 1.0 / sigma[rows.joint]
    wy = rows.y * weights[:, None]
    theta = np.linalg.lstsq(wy, rows.tau * weights, rcond=None)[0]
    scale = np.sum((wy @ theta - rows.tau * weights) ** 2) / max(wy.shape[0] - wy.shape[1], 1)
    return theta, scale * np.linalg.pinv(wy.T @ wy), sigma


# ---- physically consistent full parameters, through the pseudo-inertia J = U Uᵀ (U upper triangular)

def _pseudo_inertia(p: np.ndarray) -> np.ndarray:
    """J = [[½tr(Ī)·1 − Ī, h], [hᵀ, m]] of dynamic parameters (m, h, Ī in Pinocchio's order)."""
    m, h = p[0], p[1:4]
    xx, xy, yy, xz, yz, zz = p[4:10]
    inertia = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    j = np.zeros((4, 4))
    j[:3, :3] = 0.5 * np.trace(inertia) * np.eye(3) - inertia
    j[:3, 3] = j[3, :3] = h
    j[3, 3] = m
    return j


def _dynamic(j: np.ndarray) -> np.ndarray:
    sigma = j[:3, :3]
    inertia = np.trace(sigma) * np.eye(3) - sigma
    return np.array([j[3, 3], *j[:3, 3], inertia[0, 0], inertia[0, 1], inertia[1, 1], inertia[0, 2], inertia[1, 2],
                     inertia[2, 2]])


_UPPER = np.triu_indices(4)
_DIAGONAL = np.array([k for k, (r, c) in enumerate(zip(*_UPPER)) if r == c])
_UNIT = np.zeros((10, 4, 4))
_UNIT[np.arange(10), _UPPER[0], _UPPER[1]] = 1.0
_IS_DIAGONAL = np.isin(np.arange(10), _DIAGONAL)
# dynamic parameters (Pinocchio's order) from a pseudo-inertia: p = D · vec(J), linear
_FROM_PSEUDO = np.array([_dynamic(e.reshape(4, 4)) for e in np.eye(16)]).T


def _factor(x: np.ndarray) -> np.ndarray:
    """U of J = U Uᵀ for every body: x of shape (bodies, 10), the diagonal as its logarithm."""
    u = np.zeros((x.shape[0], 4, 4))
    u[:, _UPPER[0], _UPPER[1]] = x
    diagonal = np.arange(4)
    # bounded: a trial step of the solver far out must give a large residual, not an overflow
    u[:, diagonal, diagonal] = np.exp(np.clip(u[:, diagonal, diagonal], -LOG_BOUND, LOG_BOUND))
    return u


def _rigid(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every body's dynamic parameters from its log-Cholesky factor, and their Jacobian (bodies, 10, 10)."""
    u = _factor(x)
    j = np.einsum("bik,bjk->bij", u, u)
    p = j.reshape(-1, 16) @ _FROM_PSEUDO.T
    # dJ = dU Uᵀ + U dUᵀ for the unit change of each entry of U (a diagonal one scaled by its exp)
    du = _UNIT[None] * np.where(_IS_DIAGONAL[None, :, None, None], u[:, None], 1.0)
    dj = np.einsum("bkil,bjl->bkij", du, u)
    dj = dj + np.swapaxes(dj, 2, 3)
    return p, np.einsum("pq,bkq->bpk", _FROM_PSEUDO, dj.reshape(x.shape[0], 10, 16))


def _to_log_cholesky(p: np.ndarray) -> np.ndarray:
    flip = np.eye(4)[::-1]
    j = _pseudo_inertia(p)
    eigen = np.linalg.eigvalsh(j)
    j = j + max(0.0, 1e-9 * eigen.max() - eigen.min()) * np.eye(4)  # a nominal body on the edge of validity
    u = flip @ np.linalg.cholesky(flip @ j @ flip) @ flip  # upper triangular, J = U Uᵀ
    x = u[_UPPER].copy()
    x[_DIAGONAL] = np.log(x[_DIAGONAL])
    return x


def physically_valid(p: np.ndarray) -> bool:
    """A body's mass positive and its inertia tensor valid (triangle inequalities included): its
    pseudo-inertia positive semi-definite (a body on the boundary is flat, or a point)."""
    eigen = np.linalg.eigvalsh(_pseudo_inertia(p))
    return bool(p[0] > 0.0 and eigen.min() >= -1e-12 * eigen.max())


def consistent_parameters(base: BaseParameters, theta: np.ndarray, std: np.ndarray, nominal: np.ndarray,
                          dof: int) -> np.ndarray:
    """Full parameters with K π ≈ θ_b (weighted by 1/std), every body physically valid, friction ≥ 0.

    Friction coefficients are base parameters of their own (never grouped): they are taken as identified,
    a negative one set to zero. The bodies' parameters are fitted over their log-Cholesky factors."""
    k = base.projection()
    rigid = BODY * dof
    friction = np.maximum(theta_friction(base, theta, dof), 0.0)
    bodies = nominal[:rigid].reshape(dof, BODY)
    scale = np.maximum(np.concatenate([b[0] * np.array([1.0, *[LENGTH] * 3, *[LENGTH**2] * 6]) for b in bodies]), 1e-6)
    std = np.maximum(std, 1e-9 * np.abs(theta).max())
    weighted = k[:, :rigid] / std[:, None]
    target = (theta - k[:, rigid:] @ friction) / std
    prior = np.sqrt(PRIOR_WEIGHT) / scale

    def residual(x: np.ndarray) -> np.ndarray:
        p = _rigid(x.reshape(dof, BODY))[0].ravel()
        return np.concatenate([weighted @ p - target, prior * (p - nominal[:rigid])])

    def jacobian(x: np.ndarray) -> np.ndarray:
        dp = linalg.block_diag(*_rigid(x.reshape(dof, BODY))[1])
        return np.vstack([weighted @ dp, prior[:, None] * dp])

    from scipy import optimize  # here, as scipy.signal above: it costs every `ctm` command's start 0.5 s

    start = np.concatenate([_to_log_cholesky(b) for b in bodies])
    # A body the data puts on the boundary of validity (flat) drives a log-diagonal towards −∞, without end:
    # the evaluations are capped, the fit is long done by then.
    solution = optimize.least_squares(residual, start, jac=jacobian, method="lm", x_scale="jac", max_nfev=MAX_EVALUATIONS)
    return np.concatenate([_rigid(solution.x.reshape(dof, BODY))[0].ravel(), friction])


def theta_friction(base: BaseParameters, theta: np.ndarray, dof: int) -> np.ndarray:
    """The friction coefficients among the base parameters (they are never grouped with others)."""
    friction = np.zeros(2 * dof)
    for value, column in zip(theta, base.independent):
        if column >= BODY * dof:
            friction[column - BODY * dof] = value
    return friction


def identify(robot: Robot, samples: Samples, period: float, holdout: float = 0.3,
             validation: Samples | None = None, cutoff: float = CUTOFF, stride: int = STRIDE,
             max_condition: float = MAX_CONDITION) -> Identification:
    """Identify `robot`'s dynamics from `samples`; the fit is judged on `validation` if given, else on the
    last `holdout` share of the samples (not used for the fit)."""
    if not 0.0 < holdout < 1.0 and validation is None:
        raise IdentificationError(f"holdout must be between 0 and 1 (the share of the log kept for judging the fit), "
                                  f"got {holdout:g}")
    if validation is None:
        cut = int(round(samples.t.size * (1.0 - holdout)))
        training_part = Samples(samples.t[:cut], samples.q[:cut], samples.tau[:cut])
        validation = Samples(samples.t[cut:], samples.q[cut:], samples.tau[cut:])
    else:
        training_part = samples
    held = zero_phase(validation, period, cutoff, stride).rows(robot)
    fitted, chosen = fit_base(robot, training_part, period, cutoff, stride, max_condition)
    base, theta, std = fitted.base, fitted.theta, fitted.std
    full = consistent_parameters(base, theta, std, nominal_parameters(robot), robot.dof)
    return Identification(base, fitted.names, theta, std, fitted.condition, fitted.sigma, full, fit_of(chosen, theta),
                          fit_of(held.columns(base.independent), theta), fit_of(held, full))


def fit_base(robot: Robot, samples: Samples, period: float, cutoff: float = CUTOFF, stride: int = STRIDE,
             max_condition: float = MAX_CONDITION) -> tuple[BaseFit, Rows]:
    """The base parameters of `samples` (or an IdentificationError naming what they do not excite), and the
    regression's rows."""
    base = base_parameters(robot)
    names = base.names(robot)
    chosen = zero_phase(samples, period, cutoff, stride).rows(robot).columns(base.independent)
    theta, covariance, sigma = weighted_fit(chosen)
    condition = check_excitation(chosen.y / sigma[chosen.joint][:, None], names, max_condition)
    return BaseFit(base, names, theta, covariance, sigma, condition), chosen
