r"""Joint limits in the plan (the T-RA 2002 sequel): a repulsive potential on the joints, mapped into ``Upsilon``.

Mezouar & Chaumette's sequel ("Path planning for robust image-based control", IEEE T-RA 18(4), 2002) adds to
Eq. (1) a force that keeps the robot's joints away from their limits. Its ingredients here:

* the **joint-limit potential** (:class:`JointLimitPotential`), zero in the middle of each joint's range and
  growing to infinity at its limits, active only within a zone of width ``beta_i = rho (q_iM - q_im)``
  at each end (like the set ``C`` of Eq. (3), but continuous with its gradient at the zone's edge, so the
  planned path does not zig-zag there -- DESIGN.md, "Eq. (3)'s barrier is discontinuous"):

  .. math::

      V_q(q) = \frac12 \sum_i \Big(\frac1{d_i} - \frac1{\beta_i}\Big)^2 [d_i < \beta_i],\qquad
      d_i = \min(q_i - q_{im},\; q_{iM} - q_i)

  (the FIRAS form of Khatib's potentials; the printed form of the sequel is not reproduced here);

* the **map from the planner's variables to the joints** (:class:`ArmPlanningModel`): the camera screw of a
  step ``dUpsilon`` is ``M_Upsilon dUpsilon`` (``M_Upsilon = diag(d* gRc^T, Lw^-1)``, sec. 2 / Eq. 10, ``d* = 1``
  for the known-target planner), the flange screw is ``eVc M_Upsilon dUpsilon`` (``eVc =
  twist_transform(eMc)``, the hand-eye estimate) and the joints move by ``dq = eJ(q)^+ eVc M_Upsilon dUpsilon``
  (``eJ`` the flange Jacobian of :class:`vsplan.kinematics.KinematicChain`; the pseudo-inverse, i.e. the
  minimum-norm joint motion, for a redundant arm). Hence the **joint-limit force** added to ``F_a + F_r``:

  .. math::

      F_q = -b_q \Big(\frac{\partial q}{\partial \Upsilon}\Big)^T \nabla_q V_q
          = -b_q\, M_\Upsilon^T\, {}^eV_c^T\, ({}^eJ^+)^T\, \nabla_q V_q ;

* the **joints along the plan** (:meth:`ArmPlanningModel.track`): ``q_{k+1}`` puts the flange at
  ``wMe(Upsilon_{k+1}) = wMg gMc(Upsilon_{k+1}) cMe`` (Newton on the pose residual from ``q_k``); for a
  redundant arm the null space of the task moves the joints down ``V_q``'s gradient (the same rule as the
  servo's null-space joint-limit avoidance, :func:`null_space_avoidance`), so the plan and the servo
  resolve the redundancy alike. ``wMg`` comes from the robot's initial joints and the estimated initial
  pose: ``wMg = wMe(q_0) eMc gMi^-1``.

``tests/test_planning_joint_limits.py`` checks ``grad V_q`` and ``F_q = -d V_q(q(Upsilon)) / d Upsilon``
against finite differences. This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.errors import InvalidInputError
from vsplan.geometry import (
    Lw_inverse,
    check_rigid,
    inv_pose,
    make_pose,
    matrix_to_rotvec,
    rotvec_to_matrix,
    twist_transform,
)
from vsplan.kinematics import KinematicChain

#: Damping ``mu`` (unitless, on singular values of O(0.1-1)) of the Newton steps of :meth:`ArmPlanningModel.track`
#: and the largest joint motion of one step (rad or m); the compiled kernels use the same values.
TRACK_DAMPING = 1e-4
TRACK_MAX_STEP = 0.2

#: The zones end at this fraction of the goal configuration's margins (:class:`JointLimitPotential`).
GOAL_ZONE_FRACTION = 0.5
#: Samples of the straight path in ``Upsilon`` along which the goal joints are estimated
#: (:meth:`JointLimitSettings.model`).
GOAL_TRACK_SAMPLES = 50

#: Default width of the active zone at each end of a joint's range, as a fraction of the range.
DEFAULT_ZONE_FRACTION = 0.1


@dataclass(frozen=True)
class JointLimitPotential:
    r"""The joint-limit potential ``V_q`` and its gradient (see the module docstring).

    Attributes
    ----------
    lower, upper : ndarray, shape (n,)
        Joint limits ``q_im``, ``q_iM`` (rad or m).
    zone_fraction : float
        ``rho`` in (0, 0.5): the zone ``beta_i = rho (q_iM - q_im)`` at each end where the potential acts.
    goal_margins : ndarray, shape (n,), optional
        Margins of the goal configuration: each zone is limited to ``GOAL_ZONE_FRACTION`` of it,
        ``beta_i = min(rho (q_iM - q_im), 0.5 d_i(q_goal))``, so that ``V_q`` and its force vanish at the goal
        (else the goal is not a minimum of the total potential and the plan cannot end there -- the joint
        analogue of DESIGN.md's "a desired point closer to the border than alpha").
    """

    lower: Array
    upper: Array
    zone_fraction: float = DEFAULT_ZONE_FRACTION
    goal_margins: Array | None = None

    def __post_init__(self) -> None:
        lo = np.asarray(self.lower, dtype=float).reshape(-1)
        hi = np.asarray(self.upper, dtype=float).reshape(-1)
        if lo.shape != hi.shape or not np.all(np.isfinite(lo)) or not np.all(hi > lo):
            raise InvalidInputError("joint limits: lower and upper must be finite, same length, lower < upper")
        if not (0.0 < self.zone_fraction < 0.5):
            raise InvalidInputError(f"joint-limit zone_fraction must be in (0, 0.5), got {self.zone_fraction}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @property
    def beta(self) -> Array:
        """Width of the active zone of each joint (rad or m), shape (n,)."""
        b = self.zone_fraction * (self.upper - self.lower)
        if self.goal_margins is None:
            return b
        return np.minimum(b, GOAL_ZONE_FRACTION * np.maximum(np.asarray(self.goal_margins, dtype=float), 0.0))

    def margins(self, q: ArrayLike) -> Array:
        """``d_i = min(q_i - q_im, q_iM - q_i)``, shape (n,); negative outside the limits."""
        q = np.asarray(q, dtype=float)
        return np.minimum(q - self.lower, self.upper - q)

    def potential(self, q: ArrayLike) -> float:
        """``V_q(q)`` (1/rad^2 or 1/m^2); ``+inf`` on or outside a limit."""
        d = self.margins(q)
        if np.any(d <= 0):
            return float("inf")
        beta = self.beta
        act = d < beta
        return 0.5 * float(np.sum((1.0 / d[act] - 1.0 / beta[act]) ** 2))

    def gradient(self, q: ArrayLike) -> Array:
        r"""``\nabla_q V_q``, shape (n,): ``-(1/d_i - 1/beta_i) / d_i^2 \; \partial d_i / \partial q_i`` in the zone.

        ``\partial d_i / \partial q_i`` is +1 near the lower limit and -1 near the upper one. NaN where a joint
        is on or outside its limit.
        """
        q = np.asarray(q, dtype=float)
        d = self.margins(q)
        beta = self.beta
        g = np.zeros_like(d)
        act = d < beta
        sign = np.where(q - self.lower <= self.upper - q, 1.0, -1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            g[act] = -(1.0 / d[act] - 1.0 / beta[act]) / d[act] ** 2 * sign[act]
        g[d <= 0] = np.nan
        return g


def camera_screw_matrix(upsilon: ArrayLike, translation_scale: float = 1.0) -> Array:
    r"""``M_Upsilon = diag(s gRc^T, Lw^-1(u theta))``, shape (6, 6): camera screw per unit ``dUpsilon``.

    ``s = 1`` for the known-target planner (``Upsilon = [gtc, u theta]``, sec. 2), ``s = d*`` for the planar
    one (``Upsilon = [gtc / d*, u theta]``, Eq. 10). The screw ``(v, w)`` is expressed in the camera frame:
    ``gMc(Upsilon + h dUpsilon) = gMc(Upsilon) exp(h [M dUpsilon])`` to first order.
    """
    u = np.asarray(upsilon, dtype=float).reshape(6)
    R = rotvec_to_matrix(u[3:])
    M = np.zeros((6, 6))
    M[:3, :3] = translation_scale * R.T
    M[3:, 3:] = Lw_inverse(u[3:])
    return M


def camera_pose_of(upsilon: ArrayLike, translation_scale: float = 1.0) -> Array:
    """``gMc = [exp([u theta]_x) | s t]`` of ``Upsilon = [t, u theta]``, shape (4, 4)."""
    u = np.asarray(upsilon, dtype=float).reshape(6)
    return make_pose(rotvec_to_matrix(u[3:]), translation_scale * u[:3])


def null_space_avoidance(J: ArrayLike, grad: ArrayLike, gain: float) -> Array:
    r"""Joint motion in the null space of ``J`` down the joint-limit gradient: ``-(I - J^+ J) k \nabla V_q``.

    Zero for a non-redundant ``J`` (6 x 6 of full rank). Shape (n,).
    """
    J = np.asarray(J, dtype=float)
    n = J.shape[1]
    P = np.eye(n) - np.linalg.pinv(J) @ J
    g = np.nan_to_num(np.asarray(grad, dtype=float), nan=0.0)
    return -gain * (P @ g)


class ArmPlanningModel:
    """The robot as the planner sees it: ``q(Upsilon)`` along the plan and the joint-limit force ``F_q``.

    Parameters
    ----------
    chain : KinematicChain
        The robot's kinematics (base pose included).
    eMc : array_like, shape (4, 4)
        Hand-eye transform the planner believes in (the estimate).
    q_init : array_like, shape (n,)
        Joint positions at the initial camera pose (the robot's encoders).
    upsilon_init : array_like, shape (6,)
        ``Upsilon_0`` of the plan (gives ``gMi`` and hence ``wMg = wMe(q_0) eMc gMi^-1``).
    translation_scale : float
        ``1`` (known target) or ``d*`` (planar target), see :func:`camera_screw_matrix`.
    potential : JointLimitPotential, optional
        Default: the chain's limits with :data:`DEFAULT_ZONE_FRACTION`.
    gain : float
        ``b_q`` of ``F_q``.
    null_gain : float
        Gain of the null-space descent of ``V_q`` per plan step for a redundant arm (rad per unit gradient,
        scaled so the motion is at most ``null_step`` rad).
    null_step : float
        Largest null-space motion per plan step (rad).
    """

    def __init__(
        self,
        chain: KinematicChain,
        eMc: ArrayLike,
        q_init: ArrayLike,
        upsilon_init: ArrayLike,
        translation_scale: float = 1.0,
        potential: JointLimitPotential | None = None,
        gain: float = 1.0,
        null_gain: float = 1.0,
        null_step: float = 0.005,
    ) -> None:
        self.chain = chain
        self.eMc = check_rigid(eMc, "eMc")
        self.cMe = inv_pose(self.eMc)
        self.eVc = twist_transform(self.eMc)
        self.q_init = chain.check_q(q_init, "q_init")
        self.s = float(translation_scale)
        if not (np.isfinite(self.s) and self.s > 0):
            raise InvalidInputError(f"translation_scale must be > 0, got {translation_scale}")
        self.potential = potential or JointLimitPotential(chain.lower, chain.upper)
        if not (np.isfinite(gain) and gain >= 0):
            raise InvalidInputError(f"joint-limit gain must be >= 0, got {gain}")
        self.gain = float(gain)
        self.null_gain = float(null_gain)
        self.null_step = float(null_step)
        gMi = camera_pose_of(upsilon_init, self.s)
        self.wMg = chain.fk(self.q_init) @ self.eMc @ inv_pose(gMi)

    def with_potential(
        self, potential: JointLimitPotential, gain: float, null_gain: float = 1.0, null_step: float = 0.005
    ) -> ArmPlanningModel:
        """This model with another potential and gains (the same robot, hand-eye and ``wMg``, not recomputed)."""
        if not (np.isfinite(gain) and gain >= 0):
            raise InvalidInputError(f"joint-limit gain must be >= 0, got {gain}")
        other = copy.copy(self)
        other.potential = potential
        other.gain = float(gain)
        other.null_gain = float(null_gain)
        other.null_step = float(null_step)
        return other

    @property
    def redundant(self) -> bool:
        """Whether the arm has more than 6 joints."""
        return self.chain.n_dof > 6

    def flange_pose(self, upsilon: ArrayLike) -> Array:
        """``wMe(Upsilon) = wMg gMc(Upsilon) cMe``, shape (4, 4)."""
        return self.wMg @ camera_pose_of(upsilon, self.s) @ self.cMe

    def dq_dupsilon(self, upsilon: ArrayLike, q: ArrayLike) -> Array:
        """``dq/dUpsilon = eJ(q)^+ eVc M_Upsilon``, shape (n, 6)."""
        eJ = self.chain.jacobian(q, "flange")
        return np.linalg.pinv(eJ) @ self.eVc @ camera_screw_matrix(upsilon, self.s)

    def force(self, upsilon: ArrayLike, q: ArrayLike) -> Array:
        """``F_q = -b_q (dq/dUpsilon)^T grad V_q(q)``, shape (6,) (module docstring)."""
        g = self.potential.gradient(q)
        if not np.any(g):
            return np.zeros(6)
        return -self.gain * (self.dq_dupsilon(upsilon, q).T @ g)

    def track(self, upsilon: ArrayLike, q_prev: ArrayLike, iterations: int = 3) -> Array:
        """Joints ``q`` at ``Upsilon`` by damped Newton from ``q_prev`` (plus null-space descent when redundant).

        Each iteration is ``dq = J^T (J J^T + mu^2 I)^-1 e`` (``mu`` = :data:`TRACK_DAMPING`) on the pose residual
        ``e``, at most :data:`TRACK_MAX_STEP` rad per joint, so a pose beyond the arm's reach or through a
        singularity leaves a residual (:meth:`residual`) instead of diverging.

        Returns
        -------
        ndarray, shape (n,)
            Not clipped: a joint beyond its limit shows as a negative margin.
        """
        wMe_des = self.flange_pose(upsilon)
        q = np.array(q_prev, dtype=float)
        for it in range(iterations):
            e = _pose_residual(self.chain.fk(q), wMe_des)
            if np.linalg.norm(e) < 1e-13:
                break
            J = self.chain.jacobian(q, "mixed")
            dq = J.T @ np.linalg.solve(J @ J.T + TRACK_DAMPING**2 * np.eye(6), e)
            if it == 0 and self.redundant:
                z = null_space_avoidance(J, self.potential.gradient(q), self.null_gain)
                nz = float(np.max(np.abs(z)))
                if nz > self.null_step:
                    z *= self.null_step / nz
                dq += z
            big = float(np.max(np.abs(dq)))
            if big > TRACK_MAX_STEP:
                dq *= TRACK_MAX_STEP / big
            q = q + dq
        return q

    def kernel_data(self) -> tuple:
        """Arguments of :mod:`vsplan.planning._joint_limit_kernels` for this model.

        ``(origins, axes, revolute, tip, base, lower, upper, beta, scale, wMg, cMe, eVc, gain, null_gain,
        null_step)``.
        """
        ch = self.chain
        c = np.ascontiguousarray
        return (
            c(np.array([j.origin for j in ch.joints])),
            c(np.array([j.axis for j in ch.joints])),
            np.array([j.kind == "revolute" for j in ch.joints]),
            c(ch.tip_offset),
            c(ch.base_pose),
            c(self.potential.lower),
            c(self.potential.upper),
            c(self.potential.beta),
            self.s,
            c(self.wMg),
            c(self.cMe),
            c(self.eVc),
            self.gain,
            self.null_gain,
            self.null_step,
        )

    def residual(self, upsilon: ArrayLike, q: ArrayLike) -> float:
        """Pose residual ``||(dt, dr)||`` (m and rad) of the flange at ``q`` from its planned pose at ``Upsilon``."""
        return float(np.linalg.norm(_pose_residual(self.chain.fk(q), self.flange_pose(upsilon))))


def _pose_residual(wMe: Array, wMe_des: Array) -> Array:
    """``(p_des - p, u theta(R_des R^T))``, shape (6,), world axes."""
    return np.concatenate([wMe_des[:3, 3] - wMe[:3, 3], matrix_to_rotvec(wMe_des[:3, :3] @ wMe[:3, :3].T)])


@dataclass(frozen=True)
class JointLimitSettings:
    """What the planner needs to add the joint-limit force to Eq. (1): the robot and its state.

    Attributes
    ----------
    chain : KinematicChain
        Robot kinematics with its base pose.
    eMc : ndarray, shape (4, 4)
        Hand-eye transform the planner believes in.
    q_init : ndarray, shape (n,)
        Joints at the initial camera pose.
    gain : float
        ``b_q`` (0: the joints are tracked and reported, no force).
    zone_fraction : float
        ``rho`` of :class:`JointLimitPotential`.
    """

    chain: KinematicChain
    eMc: Array
    q_init: Array
    gain: float = 1.0
    zone_fraction: float = DEFAULT_ZONE_FRACTION

    def model(self, upsilon_init: ArrayLike, translation_scale: float) -> ArmPlanningModel:
        """The :class:`ArmPlanningModel` of a plan starting at ``upsilon_init``.

        The goal joints are estimated by tracking the straight path ``Upsilon_0 -> 0`` (``GOAL_TRACK_SAMPLES``
        samples, the same branch the plan will follow) and the potential's zones are limited by their margins
        (:class:`JointLimitPotential`, ``goal_margins``).
        """
        free = ArmPlanningModel(self.chain, self.eMc, self.q_init, upsilon_init, translation_scale, gain=0.0,
                                null_gain=0.0)  # fmt: skip
        u0 = np.asarray(upsilon_init, dtype=float).reshape(6)
        q = free.q_init
        lams = np.linspace(1.0, 0.0, GOAL_TRACK_SAMPLES + 1)[1:]
        try:  # the compiled track (numba) when available: one call, ~50x faster than the numpy reference
            from vsplan.planning import _joint_limit_kernels as jk

            O, A, rev, tip, base, lo, hi, beta, s, wMg, cMe, _, _, _, _ = free.kernel_data()
            qk = np.empty_like(q)
            jk.track_straight_path(O, A, rev, tip, base, lo, hi, beta, u0, lams, s, wMg, cMe, q, 2, TRACK_DAMPING,
                                   TRACK_MAX_STEP, qk)  # fmt: skip
            q = qk
        except ImportError:  # pragma: no cover - numba is a declared dependency
            for lam in lams:
                q = free.track(lam * u0, q, iterations=2)
        pot = JointLimitPotential(self.chain.lower, self.chain.upper, self.zone_fraction,
                                  goal_margins=free.potential.margins(q))  # fmt: skip
        return free.with_potential(pot, self.gain)


def joint_step_safe(model: ArmPlanningModel, q: Array, q_new: Array, fraction: float) -> bool:
    """Joint step rule of the plan: every joint stays inside its limits and moves by at most ``fraction`` of
    its current distance to the nearest limit (so a step never crosses a limit, like the image border rule)."""
    m = model.potential.margins(q)
    m_new = model.potential.margins(q_new)
    return bool(np.all(m_new > 0) and np.all(np.abs(q_new - q) <= fraction * m))


def planned_joints(model: ArmPlanningModel, upsilon: ArrayLike) -> Array:
    """Joints along a planned path: ``q_0 = model.q_init``, ``q_k = model.track(Upsilon_k, q_{k-1})``.

    Parameters
    ----------
    upsilon : array_like, shape (steps, 6)

    Returns
    -------
    ndarray, shape (steps, n)
    """
    U = np.asarray(upsilon, dtype=float).reshape(-1, 6)
    Q = np.empty((U.shape[0], model.chain.n_dof))
    q = model.q_init.copy()
    for k in range(U.shape[0]):
        q = model.track(U[k], q, iterations=1 if k else 3)
        Q[k] = q
    return Q


__all__ = [
    "ArmPlanningModel",
    "JointLimitSettings",
    "joint_step_safe",
    "DEFAULT_ZONE_FRACTION",
    "JointLimitPotential",
    "camera_pose_of",
    "camera_screw_matrix",
    "null_space_avoidance",
    "planned_joints",
]
