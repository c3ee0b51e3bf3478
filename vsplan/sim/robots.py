"""Fixed-base robots in the PyBullet world: the gantry6 (Afma6-like) and the xArm6 of ``pybullet_data``.

:class:`Robot` wraps one URDF body: its actuated joints (indices, names, position and velocity limits),
forward kinematics of the flange, the flange Jacobian (from ``calculateJacobian``), inverse kinematics
(PyBullet IK + Newton refinement) and kinematic velocity application.

Screw conventions follow :mod:`vsplan.geometry`: a screw ``(v, w)`` (m/s, rad/s) *expressed in a frame
a* is the velocity of the point at a's origin and the angular velocity, both in a's axes, and
``twist_transform(aMb)`` maps screws expressed in b to screws expressed in a.

Joint motion is kinematic (joint positions integrated and reset, no dynamics), hence deterministic.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np
import pybullet
from numpy.typing import ArrayLike, NDArray

from vsplan.camera import InvalidInputError
from vsplan.geometry import check_rigid, matrix_to_rotvec, twist_transform
from vsplan.sim.pbutil import pos_quat_to_pose, pose_to_pos_quat
from vsplan.sim.world import SimWorld

Array = NDArray[np.float64]

JacobianFrame = Literal["world", "flange", "mixed"]


class UnreachablePoseError(InvalidInputError):
    """Inverse kinematics could not reach a pose within tolerance and the joint limits."""


@dataclass(frozen=True)
class JointInfo:
    """One actuated joint.

    Attributes
    ----------
    index : int
        PyBullet joint index.
    name : str
    kind : {"revolute", "prismatic"}
    lower, upper : float
        Position limits (rad or m).
    max_velocity : float
        Velocity limit (rad/s or m/s), > 0.
    """

    index: int
    name: str
    kind: Literal["revolute", "prismatic"]
    lower: float
    upper: float
    max_velocity: float

    @property
    def unit(self) -> str:
        """``"rad"`` or ``"m"``."""
        return "rad" if self.kind == "revolute" else "m"


def describe_pose(M: ArrayLike) -> str:
    """Short human-readable pose: translation in m, ``u theta`` in degrees."""
    M = np.asarray(M, dtype=float)
    t = np.round(M[:3, 3], 4).tolist()
    ut = np.round(np.rad2deg(matrix_to_rotvec(M[:3, :3])), 2).tolist()
    return f"[t={t} m, u theta={ut} deg]"


def damped_least_squares(J: ArrayLike, x: ArrayLike, damping: float) -> Array:
    """``J^T (J J^T + damping^2 I)^-1 x``: shape (6, n), (6,) -> (n,).

    Parameters
    ----------
    J : array_like, shape (m, n)
    x : array_like, shape (m,)
    damping : float
        ``lambda >= 0``, in the units of ``J``'s singular values.
    """
    J = np.asarray(J, dtype=float)
    x = np.asarray(x, dtype=float)
    A = J @ J.T + damping**2 * np.eye(J.shape[0])
    return J.T @ np.linalg.solve(A, x)


def pose_residual(wMe: ArrayLike, wMe_des: ArrayLike) -> Array:
    """Error screw ``(p_des - p, u theta of R_des R^T)``, shape (6,), m and rad, world axes."""
    wMe = np.asarray(wMe, dtype=float)
    wMe_des = np.asarray(wMe_des, dtype=float)
    return np.concatenate(
        [wMe_des[:3, 3] - wMe[:3, 3], matrix_to_rotvec(wMe_des[:3, :3] @ wMe[:3, :3].T)]
    )


class Robot:
    """A fixed-base serial robot loaded from a URDF into a :class:`SimWorld`.

    Parameters
    ----------
    world : SimWorld
    urdf_path : str or Path
        URDF file (absolute, or relative to ``pybullet_data``).
    flange_link : str or None
        Name of the flange link; ``None`` takes the last link.
    base_pose : array_like, shape (4, 4), optional
        ``wMb``, pose of the URDF base frame in the world (m). Identity by default.
    name : str
        Human-readable name used in messages.

    Attributes
    ----------
    body : int
        PyBullet body id.
    joints : tuple of JointInfo
        Actuated (revolute/prismatic) joints in chain order.
    flange_index : int
        PyBullet link index of the flange.
    lower, upper, max_velocity : ndarray, shape (n,)
        Joint limits (rad or m; rad/s or m/s).
    """

    def __init__(
        self,
        world: SimWorld,
        urdf_path: str | Path,
        flange_link: str | None = None,
        base_pose: ArrayLike | None = None,
        name: str = "robot",
    ) -> None:
        self.world = world
        self.name = name
        c = world.client
        wMb = np.eye(4) if base_pose is None else check_rigid(base_pose, "base_pose")
        self.base_pose = wMb
        pos, quat = pose_to_pos_quat(wMb)
        self.body = int(c.loadURDF(str(urdf_path), pos, quat, useFixedBase=True))
        joints: list[JointInfo] = []
        link_names: dict[str, int] = {}
        for j in range(c.getNumJoints(self.body)):
            info = c.getJointInfo(self.body, j)
            link_names[info[12].decode()] = j
            jtype = info[2]
            if jtype not in (pybullet.JOINT_REVOLUTE, pybullet.JOINT_PRISMATIC):
                continue
            lower, upper, vmax = float(info[8]), float(info[9]), float(info[11])
            if not (lower < upper) or vmax <= 0:
                raise InvalidInputError(
                    f"{name}: joint '{info[1].decode()}' needs position limits lower < upper and a "
                    f"velocity limit > 0 in the URDF, got [{lower}, {upper}], {vmax}"
                )
            kind: Literal["revolute", "prismatic"] = (
                "revolute" if jtype == pybullet.JOINT_REVOLUTE else "prismatic"
            )
            joints.append(JointInfo(j, info[1].decode(), kind, lower, upper, vmax))
        if not joints:
            raise InvalidInputError(f"{name}: URDF {urdf_path} has no actuated joint")
        self.joints = tuple(joints)
        if flange_link is None:
            self.flange_index = c.getNumJoints(self.body) - 1
        else:
            if flange_link not in link_names:
                raise InvalidInputError(f"{name}: no link named '{flange_link}' in {urdf_path}")
            self.flange_index = link_names[flange_link]
        self.lower = np.array([jt.lower for jt in self.joints])
        self.upper = np.array([jt.upper for jt in self.joints])
        self.max_velocity = np.array([jt.max_velocity for jt in self.joints])
        q0 = np.clip(np.zeros(self.n_dof), self.lower, self.upper)
        self.set_joint_positions(q0)

    # ------------------------------------------------------------------ state
    @property
    def n_dof(self) -> int:
        """Number of actuated joints."""
        return len(self.joints)

    @property
    def joint_indices(self) -> list[int]:
        """PyBullet indices of the actuated joints."""
        return [jt.index for jt in self.joints]

    @property
    def joint_names(self) -> list[str]:
        """Names of the actuated joints."""
        return [jt.name for jt in self.joints]

    def _check_q(self, q: ArrayLike, what: str = "q") -> Array:
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (self.n_dof,) or not np.all(np.isfinite(q)):
            raise InvalidInputError(f"{self.name}: {what} must be {self.n_dof} finite values, got {q!r}")
        return q

    def set_joint_positions(self, q: ArrayLike, qdot: ArrayLike | None = None) -> None:
        """Reset the joints to ``q`` (rad or m), velocities to ``qdot`` (zero by default)."""
        q = self._check_q(q)
        v = np.zeros(self.n_dof) if qdot is None else self._check_q(qdot, "qdot")
        c = self.world.client
        for jt, qi, vi in zip(self.joints, q, v, strict=True):
            c.resetJointState(self.body, jt.index, float(qi), float(vi))

    def joint_state(self) -> tuple[Array, Array]:
        """Joint positions and velocities, each shape (n,) (rad or m; rad/s or m/s)."""
        states = self.world.client.getJointStates(self.body, self.joint_indices)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def joint_positions(self) -> Array:
        """Joint positions, shape (n,)."""
        return self.joint_state()[0]

    @contextmanager
    def _temporarily_at(self, q: ArrayLike | None) -> Iterator[None]:
        """Evaluate at ``q`` and restore the current state afterwards (no-op when ``q`` is None)."""
        if q is None:
            yield
            return
        q_save, v_save = self.joint_state()
        self.set_joint_positions(q)
        try:
            yield
        finally:
            self.set_joint_positions(q_save, v_save)

    def within_limits(self, q: ArrayLike, tol: float = 1e-9) -> bool:
        """Whether every joint of ``q`` is inside its position limits (within ``tol``)."""
        q = self._check_q(q)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    # ------------------------------------------------------------- kinematics
    def _flange_pose_now(self) -> Array:
        ls = self.world.client.getLinkState(self.body, self.flange_index, computeForwardKinematics=True)
        return pos_quat_to_pose(ls[4], ls[5])

    def flange_pose(self, q: ArrayLike | None = None) -> Array:
        """Forward kinematics ``wMe``, shape (4, 4) (m), at ``q`` or at the current state."""
        with self._temporarily_at(q):
            return self._flange_pose_now()

    def _jacobian_mixed_now(self) -> Array:
        """PyBullet Jacobian of the flange *origin*: rows (v of the origin, w), world axes, (6, n)."""
        c = self.world.client
        q = self.joint_positions()
        # PyBullet's documentation says the point is "in link local coordinates around its centre of
        # mass"; measured on the xArm6 (inertial frame offset ~1 cm), the point is in the URDF *link*
        # frame: [0, 0, 0] is the flange origin (tests/test_sim_robots.py checks it against finite
        # differences of flange_pose).
        zeros = [0.0] * self.n_dof
        lin, ang = c.calculateJacobian(self.body, self.flange_index, [0.0, 0.0, 0.0], q.tolist(), zeros, zeros)
        return np.vstack([np.asarray(lin, dtype=float), np.asarray(ang, dtype=float)])

    def jacobian(self, q: ArrayLike | None = None, frame: JacobianFrame = "world") -> Array:
        """Flange Jacobian ``dT/dq``, shape (6, n), from ``calculateJacobian``.

        Parameters
        ----------
        q : array_like, shape (n,), optional
            Joint positions (rad or m); current state by default.
        frame : {"world", "flange", "mixed"}
            How the flange screw ``T = (v, w)`` (m/s, rad/s) is expressed:

            - ``"world"``: in the world frame, as :func:`vsplan.geometry.twist_transform` defines it
              (``v`` = velocity of the point at the world origin): ``wJ = twist_transform(wMe) @ eJ``.
            - ``"flange"``: in the flange frame, ``eJ`` (what a camera screw maps to through ``eMc``).
            - ``"mixed"``: PyBullet's native form, velocity of the flange origin and angular velocity,
              both in world axes: ``[[wRe, 0], [0, wRe]] @ eJ``.

        Returns
        -------
        ndarray, shape (6, n)
        """
        with self._temporarily_at(q):
            Jm = self._jacobian_mixed_now()
            wMe = self._flange_pose_now()
        if frame == "mixed":
            return Jm
        R = wMe[:3, :3]
        eJ = np.vstack([R.T @ Jm[:3], R.T @ Jm[3:]])
        if frame == "flange":
            return eJ
        if frame == "world":
            return twist_transform(wMe) @ eJ
        raise InvalidInputError(f"frame must be 'world', 'flange' or 'mixed', got {frame!r}")

    # --------------------------------------------------------------------- IK
    def _wrap_into_limits(self, q: Array, q_ref: Array) -> Array:
        """Shift revolute joints by multiples of 2 pi into their limits, closest to ``q_ref``."""
        q = q.copy()
        for i, jt in enumerate(self.joints):
            if jt.kind != "revolute":
                continue
            ks = np.arange(-3, 4)
            cands = q[i] + 2.0 * np.pi * ks
            ok = (cands >= jt.lower - 1e-12) & (cands <= jt.upper + 1e-12)
            if np.any(ok):
                c = cands[ok]
                q[i] = c[np.argmin(np.abs(c - q_ref[i]))]
        return q

    def _newton(self, wMe_des: Array, q_start: Array, max_iter: int) -> tuple[Array, float, float]:
        """Damped Newton on the pose residual, joints clipped to their limits each step."""
        q = np.clip(q_start, self.lower, self.upper)
        err_p = err_r = np.inf
        for _ in range(max_iter):
            self.set_joint_positions(q)
            e = pose_residual(self._flange_pose_now(), wMe_des)
            err_p, err_r = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            if err_p < 1e-10 and err_r < 1e-10:
                break
            J = self._jacobian_mixed_now()
            dq = damped_least_squares(J, e, 1e-6)
            step = float(np.max(np.abs(dq)))
            if step > 0.5:  # keep steps in the linear region
                dq *= 0.5 / step
            q = np.clip(q + dq, self.lower, self.upper)
        return q, err_p, err_r

    def solve_ik(
        self,
        wMe_desired: ArrayLike,
        q0: ArrayLike | None = None,
        tol_position: float = 1e-4,
        tol_rotation: float = 1e-4,
        max_iter: int = 60,
        n_random_starts: int = 8,
        seed: int = 0,
    ) -> Array:
        """Joint positions reaching the flange pose ``wMe_desired``; the robot state is left unchanged.

        Starts from ``q0`` (default: the current joints), then PyBullet's null-space IK from there, the
        mid-range configuration and ``n_random_starts`` seeded random configurations; each start is
        refined by Newton iterations on the flange Jacobian, joints clipped to their limits. Revolute
        joints are finally shifted by multiples of 2 pi into their limits, closest to ``q0``.

        Parameters
        ----------
        wMe_desired : array_like, shape (4, 4)
            Desired flange pose in the world (m).
        q0 : array_like, shape (n,), optional
            Preferred configuration (rad or m).
        tol_position, tol_rotation : float
            Acceptance tolerances (m, rad).

        Returns
        -------
        ndarray, shape (n,)

        Raises
        ------
        UnreachablePoseError
            If no start reaches the pose within the tolerances inside the joint limits; the message
            names the pose and the best residual.
        NotRigidError
            If ``wMe_desired`` is not a rigid transform.
        """
        wMe_des = check_rigid(wMe_desired, "wMe_desired")
        q_save, v_save = self.joint_state()
        q_ref = q_save if q0 is None else self._check_q(q0, "q0")
        rng = np.random.default_rng(seed)
        best = (np.inf, np.inf)
        try:
            for q_start in self._ik_starts(wMe_des, q_ref, n_random_starts, rng):
                q, ep, er = self._newton(wMe_des, q_start, max_iter)
                if ep + er < sum(best):
                    best = (ep, er)
                if ep <= tol_position and er <= tol_rotation:
                    q = self._wrap_into_limits(q, q_ref)
                    if self.within_limits(q):
                        return q
        finally:
            self.set_joint_positions(q_save, v_save)
        raise UnreachablePoseError(
            f"{self.name}: flange pose wMe={describe_pose(wMe_des)} is unreachable within "
            f"{tol_position:g} m / {tol_rotation:g} rad inside the joint limits "
            f"(best residual {best[0]:.3g} m, {best[1]:.3g} rad)"
        )

    def _ik_starts(
        self, wMe_des: Array, q_ref: Array, n_random: int, rng: np.random.Generator
    ) -> Iterator[Array]:
        yield np.clip(q_ref, self.lower, self.upper)
        yield self._pybullet_ik(wMe_des, q_ref)
        yield 0.5 * (self.lower + self.upper)
        for _ in range(n_random):
            yield rng.uniform(self.lower, self.upper)

    def _pybullet_ik(self, wMe_des: Array, q_ref: Array) -> Array:
        """PyBullet's damped IK (null space towards ``q_ref``) for the flange link frame.

        (Measured: ``calculateInverseKinematics`` targets the URDF link frame, not the inertial frame.)
        """
        c = self.world.client
        self.set_joint_positions(np.clip(q_ref, self.lower, self.upper))
        pos, quat = pose_to_pos_quat(wMe_des)
        q = c.calculateInverseKinematics(
            self.body,
            self.flange_index,
            pos,
            quat,
            lowerLimits=self.lower.tolist(),
            upperLimits=self.upper.tolist(),
            jointRanges=(self.upper - self.lower).tolist(),
            restPoses=np.clip(q_ref, self.lower, self.upper).tolist(),
            maxNumIterations=200,
            residualThreshold=1e-8,
        )
        return np.asarray(q, dtype=float)[: self.n_dof]

    # -------------------------------------------------------------- actuation
    def scale_to_velocity_limits(self, qdot: ArrayLike) -> tuple[Array, bool]:
        """Scale ``qdot`` uniformly (direction kept) so every ``|qdot_i| <= max_velocity_i``.

        Returns
        -------
        qdot_scaled : ndarray, shape (n,)
        saturated : bool
            Whether a scale < 1 was applied.
        """
        qdot = self._check_q(qdot, "qdot")
        ratio = float(np.max(np.abs(qdot) / self.max_velocity))
        if ratio <= 1.0:
            return qdot, False
        return qdot / ratio, True

    def step_joint_velocities(self, qdot: ArrayLike, duration: float) -> tuple[Array, Array, str | None]:
        """Move the joints at ``qdot`` for ``duration`` seconds (kinematic, exact, deterministic).

        Joints that would pass a position limit stop at it.

        Parameters
        ----------
        qdot : array_like, shape (n,)
            Joint velocities (rad/s or m/s), assumed already within the velocity limits.
        duration : float
            Seconds, > 0.

        Returns
        -------
        q : ndarray, shape (n,)
            New joint positions.
        qdot_effective : ndarray, shape (n,)
            Achieved velocities (zero on a joint stopped at a limit).
        joint_limit : str or None
            E.g. ``"joint 'y' at upper limit 0.8 m"`` for the first joint at a limit, else ``None``.
        """
        qdot = self._check_q(qdot, "qdot")
        if not (duration > 0):
            raise InvalidInputError(f"duration must be > 0 s, got {duration}")
        q = self.joint_positions()
        q_new = q + qdot * duration
        hit: str | None = None
        for i, jt in enumerate(self.joints):
            if q_new[i] >= jt.upper and qdot[i] > 0:
                q_new[i] = jt.upper
                hit = hit or f"joint '{jt.name}' at upper limit {jt.upper:.4g} {jt.unit}"
            elif q_new[i] <= jt.lower and qdot[i] < 0:
                q_new[i] = jt.lower
                hit = hit or f"joint '{jt.name}' at lower limit {jt.lower:.4g} {jt.unit}"
        q_new = np.clip(q_new, self.lower, self.upper)
        qdot_eff = (q_new - q) / duration
        self.set_joint_positions(q_new, qdot_eff)
        return q_new, qdot_eff, hit


def gantry6_urdf_path() -> Path:
    """Path of the packaged ``gantry6.urdf``."""
    return Path(str(resources.files("vsplan.sim") / "assets" / "gantry6.urdf"))


def load_gantry6(world: SimWorld, base_pose: ArrayLike | None = None) -> Robot:
    """The 6-DOF gantry (3 prismatic + 3 revolute wrist) of ``assets/gantry6.urdf``, flange ``flange``."""
    return Robot(world, gantry6_urdf_path(), flange_link="flange", base_pose=base_pose, name="gantry6")


def load_xarm6(world: SimWorld, base_pose: ArrayLike | None = None, visible: bool = True) -> Robot:
    """The xArm6 of ``pybullet_data`` (``xarm/xarm6_robot.urdf``), fixed base, flange = last link.

    Parameters
    ----------
    visible : bool
        ``False`` makes every link transparent to the renderer (the arm never appears in images).
    """
    robot = Robot(world, "xarm/xarm6_robot.urdf", flange_link=None, base_pose=base_pose, name="xarm6")
    if not visible:
        c = world.client
        for link in range(-1, c.getNumJoints(robot.body)):
            c.changeVisualShape(robot.body, link, rgbaColor=[0.0, 0.0, 0.0, 0.0])
    return robot


ROBOT_NAMES = ("gantry", "gantry6", "xarm6")


def load_robot(world: SimWorld, name: str, base_pose: ArrayLike | None = None, visible: bool = True) -> Robot:
    """Load a robot by name: ``"gantry"``/``"gantry6"`` or ``"xarm6"``."""
    if name in ("gantry", "gantry6"):
        return load_gantry6(world, base_pose)
    if name == "xarm6":
        return load_xarm6(world, base_pose, visible=visible)
    raise InvalidInputError(f"unknown robot {name!r}; expected one of {ROBOT_NAMES}")


__all__ = [
    "JointInfo",
    "Robot",
    "UnreachablePoseError",
    "damped_least_squares",
    "gantry6_urdf_path",
    "load_gantry6",
    "load_robot",
    "load_xarm6",
]
