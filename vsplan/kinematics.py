"""Serial-robot kinematics from a URDF, in numpy: joint limits, forward kinematics, Jacobian, inverse kinematics.

:class:`KinematicChain` reads the joints on the path from the URDF's root link to a tip link (their
``<origin>``, ``<axis>`` and ``<limit>``) and evaluates, without any simulator,

.. math::

    {}^{w}M_e(q) = {}^{w}M_b \\prod_{i} O_i \\, \\mathrm{Rot}(a_i, q_i) \\; (\\text{or } \\mathrm{Trans}(a_i q_i)),

and the geometric Jacobian. The planner's joint-limit potential (:mod:`vsplan.planning.joint_limits`) and the
simulator's robots (:mod:`vsplan.sim.robots`, where it is checked against PyBullet's forward kinematics and
``calculateJacobian``) share it.

Screw conventions follow :mod:`vsplan.geometry`: a screw ``(v, w)`` (m/s, rad/s) *expressed in a frame a* is
the velocity of the point at a's origin and the angular velocity, both in a's axes.

This module imports neither PyBullet nor MCAP (it is part of the math layer).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.errors import InvalidInputError, UnreachablePoseError, URDFError
from vsplan.geometry import check_rigid, make_pose, matrix_to_rotvec, rotvec_to_matrix

JacobianFrame = Literal["world", "flange", "mixed"]


@dataclass(frozen=True)
class ChainJoint:
    """One actuated joint of a :class:`KinematicChain`.

    Attributes
    ----------
    name : str
    kind : {"revolute", "prismatic"}
    origin : ndarray, shape (4, 4)
        Pose of the joint frame in the parent link frame (URDF ``<origin>``), including the fixed joints
        between the previous actuated joint and this one.
    axis : ndarray, shape (3,)
        Unit joint axis in the joint frame.
    lower, upper : float
        Position limits (rad or m).
    max_velocity : float
        Velocity limit (rad/s or m/s), > 0.
    max_effort : float
        Effort limit (N m or N), > 0.
    """

    name: str
    kind: Literal["revolute", "prismatic"]
    origin: Array
    axis: Array
    lower: float
    upper: float
    max_velocity: float
    max_effort: float


def rpy_to_matrix(rpy: ArrayLike) -> Array:
    """URDF ``rpy`` (rad) to a rotation matrix, ``R = Rz(yaw) Ry(pitch) Rx(roll)``, shape (3, 3)."""
    r, p, y = np.asarray(rpy, dtype=float).reshape(3)
    return rotvec_to_matrix([0.0, 0.0, y]) @ rotvec_to_matrix([0.0, p, 0.0]) @ rotvec_to_matrix([r, 0.0, 0.0])


def _origin(elem: ET.Element | None) -> Array:
    if elem is None:
        return np.eye(4)
    xyz = [float(x) for x in elem.get("xyz", "0 0 0").split()]
    rpy = [float(x) for x in elem.get("rpy", "0 0 0").split()]
    return make_pose(rpy_to_matrix(rpy), xyz)


def _axis_rotation(axis: Array, angle: float) -> Array:
    return rotvec_to_matrix(axis * angle)


class KinematicChain:
    """The serial chain from a URDF's root link to ``tip_link``, with the base at ``base_pose``.

    Parameters
    ----------
    joints : sequence of ChainJoint
        Actuated joints from the base outwards.
    tip_offset : array_like, shape (4, 4)
        Pose of the tip link in the frame of the last actuated joint (fixed joints after it).
    base_pose : array_like, shape (4, 4), optional
        ``wMb``, pose of the URDF root link in the world (m); identity by default.
    name : str
        Used in messages.

    Attributes
    ----------
    lower, upper, max_velocity, max_effort : ndarray, shape (n,)
    """

    def __init__(
        self,
        joints: list[ChainJoint],
        tip_offset: ArrayLike,
        base_pose: ArrayLike | None = None,
        name: str = "robot",
    ) -> None:
        if not joints:
            raise URDFError(f"{name}: the chain has no actuated joint")
        self.name = name
        self.joints = tuple(joints)
        self.tip_offset = check_rigid(tip_offset, "tip_offset")
        self.base_pose = np.eye(4) if base_pose is None else check_rigid(base_pose, "base_pose")
        self.lower = np.array([j.lower for j in joints])
        self.upper = np.array([j.upper for j in joints])
        self.max_velocity = np.array([j.max_velocity for j in joints])
        self.max_effort = np.array([j.max_effort for j in joints])
        self._revolute = np.array([j.kind == "revolute" for j in joints])

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_urdf(
        cls, path: str | Path, tip_link: str | None = None, base_pose: ArrayLike | None = None, name: str = "robot"
    ) -> KinematicChain:
        """Read the chain root -> ``tip_link`` of the URDF at ``path``.

        Parameters
        ----------
        path : str or Path
            URDF file.
        tip_link : str, optional
            Name of the tip (flange) link; default: the last link of the file.
        base_pose : array_like, shape (4, 4), optional
        name : str

        Raises
        ------
        URDFError
            Unreadable file, unknown link, a joint type other than fixed/revolute/prismatic on the chain,
            or an actuated joint without position limits ``lower < upper`` or a velocity limit > 0.
        """
        path = Path(path)
        try:
            root = ET.parse(path).getroot()
        except (OSError, ET.ParseError) as exc:
            raise URDFError(f"{path}: cannot read the URDF: {exc}") from None
        links = [lk.get("name") for lk in root.findall("link")]
        if not links:
            raise URDFError(f"{path}: no <link>")
        tip = tip_link if tip_link is not None else links[-1]
        if tip not in links:
            raise URDFError(f"{path}: no link named {tip!r}")
        by_child = {}
        for je in root.findall("joint"):
            child = je.find("child")
            if child is not None:
                by_child[child.get("link")] = je
        path_joints: list[ET.Element] = []
        link = tip
        while link in by_child:
            je = by_child[link]
            path_joints.append(je)
            link = je.find("parent").get("link")  # type: ignore[union-attr]
        path_joints.reverse()
        joints: list[ChainJoint] = []
        pending = np.eye(4)
        for je in path_joints:
            jname, jtype = je.get("name"), je.get("type")
            O = pending @ _origin(je.find("origin"))
            if jtype == "fixed":
                pending = O
                continue
            if jtype not in ("revolute", "prismatic"):
                raise URDFError(f"{path}: joint {jname!r} has type {jtype!r}; only fixed, revolute, prismatic")
            ax_el = je.find("axis")
            axis = np.array([float(x) for x in (ax_el.get("xyz") if ax_el is not None else "1 0 0").split()])
            nrm = float(np.linalg.norm(axis))
            if nrm < 1e-12:
                raise URDFError(f"{path}: joint {jname!r} has a zero axis")
            lim = je.find("limit")
            if lim is None:
                raise URDFError(f"{path}: joint {jname!r} has no <limit>")
            lower, upper = float(lim.get("lower", "0")), float(lim.get("upper", "0"))
            vmax, effort = float(lim.get("velocity", "0")), float(lim.get("effort", "0"))
            if not (lower < upper) or vmax <= 0 or effort <= 0:
                raise URDFError(
                    f"{path}: joint {jname!r} needs limits lower < upper, velocity > 0 and effort > 0, got "
                    f"[{lower}, {upper}], {vmax}, {effort}"
                )
            joints.append(ChainJoint(jname, jtype, O, axis / nrm, lower, upper, vmax, effort))  # type: ignore[arg-type]
            pending = np.eye(4)
        return cls(joints, pending, base_pose=base_pose, name=name)

    # ------------------------------------------------------------------- basics
    @property
    def n_dof(self) -> int:
        """Number of actuated joints ``n``."""
        return len(self.joints)

    @property
    def joint_names(self) -> list[str]:
        """Names of the actuated joints, base outwards."""
        return [j.name for j in self.joints]

    def check_q(self, q: ArrayLike, what: str = "q") -> Array:
        """``q`` as a float array of shape (n,); :class:`InvalidInputError` otherwise (names ``what``)."""
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (self.n_dof,) or not np.all(np.isfinite(q)):
            raise InvalidInputError(f"{self.name}: {what} must be {self.n_dof} finite values, got {q!r}")
        return q

    def margins(self, q: ArrayLike) -> Array:
        """Distance of each joint to its nearest limit, ``min(q - lower, upper - q)``, shape (n,) (rad or m)."""
        q = self.check_q(q)
        return np.minimum(q - self.lower, self.upper - q)

    def within_limits(self, q: ArrayLike, margin: float = 0.0) -> bool:
        """Whether every joint is at least ``margin`` inside its limits."""
        return bool(np.all(self.margins(q) >= margin))

    # --------------------------------------------------------------- kinematics
    def _frames(self, q: Array) -> tuple[Array, Array, Array]:
        """World joint axes (n, 3), joint origins (n, 3) and the tip pose (4, 4)."""
        T = self.base_pose.copy()
        axes = np.empty((self.n_dof, 3))
        points = np.empty((self.n_dof, 3))
        for i, jt in enumerate(self.joints):
            T = T @ jt.origin
            axes[i] = T[:3, :3] @ jt.axis
            points[i] = T[:3, 3]
            M = np.eye(4)
            if jt.kind == "revolute":
                M[:3, :3] = _axis_rotation(jt.axis, q[i])
            else:
                M[:3, 3] = jt.axis * q[i]
            T = T @ M
        return axes, points, T @ self.tip_offset

    def fk(self, q: ArrayLike) -> Array:
        """Forward kinematics ``wMe(q)``, shape (4, 4) (m)."""
        return self._frames(self.check_q(q))[2]

    def jacobian(self, q: ArrayLike, frame: JacobianFrame = "flange") -> Array:
        r"""Geometric Jacobian of the tip, shape (6, n).

        Column ``i`` is the tip screw per unit ``qdot_i``: for a revolute joint with world axis ``z_i`` through
        ``p_i``, ``(z_i \times (p_e - p_i), z_i)`` in the ``"mixed"`` form; for a prismatic one ``(z_i, 0)``.

        Parameters
        ----------
        q : array_like, shape (n,)
        frame : {"flange", "world", "mixed"}
            ``"flange"``: the tip screw expressed in the tip frame ``eJ``; ``"world"``: expressed in the world
            frame (``v`` = velocity of the point at the world origin); ``"mixed"``: velocity of the tip origin
            and angular velocity, world axes (PyBullet's ``calculateJacobian`` form).
        """
        axes, points, wMe = self._frames(self.check_q(q))
        pe = wMe[:3, 3]
        Jm = np.zeros((6, self.n_dof))
        rev = self._revolute
        Jm[:3, rev] = np.cross(axes[rev], pe - points[rev]).T
        Jm[3:, rev] = axes[rev].T
        Jm[:3, ~rev] = axes[~rev].T
        if frame == "mixed":
            return Jm
        R = wMe[:3, :3]
        if frame == "flange":
            return np.vstack([R.T @ Jm[:3], R.T @ Jm[3:]])
        if frame == "world":
            return np.vstack([Jm[:3] - np.cross(Jm[3:].T, pe).T, Jm[3:]])  # v at the world origin: v_e - w x p_e
        raise InvalidInputError(f"frame must be 'flange', 'world' or 'mixed', got {frame!r}")

    # ---------------------------------------------------------------------- IK
    def ik(
        self,
        wMe_desired: ArrayLike,
        q0: ArrayLike | None = None,
        margin: float = 0.0,
        tol_position: float = 1e-6,
        tol_rotation: float = 1e-6,
        max_iter: int = 100,
        n_random_starts: int = 16,
        seed: int = 0,
        null_gain: float = 0.2,
    ) -> Array:
        """Joint positions reaching the tip pose ``wMe_desired``, every joint ``margin`` inside its limits.

        Damped Newton iterations on the pose residual from ``q0`` (default: mid-range), then from the
        mid-range configuration and ``n_random_starts`` seeded random configurations; joints are clipped to
        the limits shrunk by ``margin``. For a redundant chain (``n > 6``) each step also moves, in the null
        space of the task, towards the middle of the joint range (gain ``null_gain``). Among the starts that
        reach the pose, the solution with the largest minimum joint margin is returned (ties: closest to
        ``q0``).

        Parameters
        ----------
        wMe_desired : array_like, shape (4, 4)
        q0 : array_like, shape (n,), optional
        margin : float
            Required distance to every joint limit (rad or m), >= 0.
        tol_position, tol_rotation : float
            Acceptance (m, rad).

        Returns
        -------
        ndarray, shape (n,)

        Raises
        ------
        UnreachablePoseError
            No start reached the pose inside the shrunk limits (the message gives the best residual).
        """
        wMe_des = check_rigid(wMe_desired, "wMe_desired")
        if not (np.isfinite(margin) and margin >= 0) or np.any(self.upper - self.lower <= 2 * margin):
            raise InvalidInputError(
                f"{self.name}: margin must be >= 0 and below half of every joint range, got {margin}"
            )
        lo, hi = self.lower + margin, self.upper - margin
        mid = 0.5 * (self.lower + self.upper)
        q_ref = mid if q0 is None else self.check_q(q0, "q0")
        rng = np.random.default_rng(seed)
        starts = [np.clip(q_ref, lo, hi), mid] + [rng.uniform(lo, hi) for _ in range(n_random_starts)]
        best_res = np.inf
        sols: list[Array] = []
        for start in starts:
            q, res = self._newton(wMe_des, start, lo, hi, max_iter, null_gain)
            best_res = min(best_res, res[0] + res[1])
            if res[0] <= tol_position and res[1] <= tol_rotation:
                sols.append(q)
                if start is starts[0] and q0 is not None:
                    break  # the preferred start succeeded: keep the branch the caller asked for
        if not sols:
            raise UnreachablePoseError(
                f"{self.name}: tip pose unreachable with every joint {margin:g} inside its limits "
                f"(t = {np.round(wMe_des[:3, 3], 4).tolist()} m; best residual {best_res:.3g})"
            )
        m = np.array([self.margins(s).min() for s in sols])
        d = np.array([np.linalg.norm(s - q_ref) for s in sols])
        order = np.lexsort((d, -np.round(m, 3)))
        return sols[int(order[0])]

    def ik_continuation(
        self, wMe_desired: ArrayLike, q_start: ArrayLike, margin: float = 0.0, samples: int = 60
    ) -> Array:
        """Joints at ``wMe_desired`` reached *continuously* from ``q_start``: Newton from sample to sample along the
        straight interpolation of the tip pose (translation linear, rotation along its geodesic).

        This is the configuration a motion from ``q_start`` to the pose ends in (the branch, and for revolute
        joints with more than one turn of range, the turn), which :meth:`ik` from random starts does not know.

        Raises
        ------
        UnreachablePoseError
            The interpolated path leaves the workspace or the joint limits, or the end is closer than
            ``margin`` to a limit.
        """
        wMe_des = check_rigid(wMe_desired, "wMe_desired")
        q = self.check_q(q_start, "q_start")
        M0 = self.fk(q)
        D = np.linalg.inv(M0) @ wMe_des
        w = matrix_to_rotvec(D[:3, :3])
        for lam in np.linspace(0.0, 1.0, int(samples) + 1)[1:]:
            M = M0 @ make_pose(rotvec_to_matrix(lam * w), lam * D[:3, 3])
            q, res = self._newton(M, q, self.lower, self.upper, 30, 0.0)
            if res[0] > 1e-6 or res[1] > 1e-6:
                raise UnreachablePoseError(
                    f"{self.name}: the straight tip path to t = {np.round(wMe_des[:3, 3], 4).tolist()} m leaves the "
                    f"workspace or the joint limits at {lam:.0%} of the way"
                )
        if self.margins(q).min() < margin:
            raise UnreachablePoseError(
                f"{self.name}: the tip pose reached continuously is {self.margins(q).min():.3f} from a joint limit "
                f"(< {margin:g})"
            )
        return q

    def _newton(
        self, wMe_des: Array, q: Array, lo: Array, hi: Array, max_iter: int, null_gain: float
    ) -> tuple[Array, tuple[float, float]]:
        n = self.n_dof
        mid = 0.5 * (self.lower + self.upper)
        half = 0.5 * (self.upper - self.lower)
        res = (np.inf, np.inf)
        for _ in range(max_iter):
            wMe = self.fk(q)
            e = np.concatenate([wMe_des[:3, 3] - wMe[:3, 3], matrix_to_rotvec(wMe_des[:3, :3] @ wMe[:3, :3].T)])
            res = (float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:])))
            if res[0] < 1e-10 and res[1] < 1e-10:
                break
            J = self.jacobian(q, "mixed")
            A = J @ J.T + 1e-8 * np.eye(6)
            Jp = J.T @ np.linalg.inv(A)
            dq = Jp @ e
            if n > 6:
                dq += (np.eye(n) - Jp @ J) @ (null_gain * (mid - q) / half**2 * half.mean())
            step = float(np.max(np.abs(dq)))
            if step > 0.5:
                dq *= 0.5 / step
            q = np.clip(q + dq, lo, hi)
        return q, res


def scale_to_velocity_limits(qdot: ArrayLike, max_velocity: ArrayLike) -> tuple[Array, float]:
    r"""Scale a joint velocity vector uniformly so every ``|qdot_i| <= max_velocity_i``.

    .. math:: \dot q' = \dot q / \max(1, \max_i |\dot q_i| / \dot q_{i,\max})

    The direction of ``qdot`` (hence of the tip screw ``J qdot``) is kept.

    Returns
    -------
    qdot_scaled : ndarray, shape (n,)
    scale : float
        The factor applied, in (0, 1]; < 1 when a limit was active.
    """
    qdot = np.asarray(qdot, dtype=float).reshape(-1)
    ratio = float(np.max(np.abs(qdot) / np.asarray(max_velocity, dtype=float)))
    if ratio <= 1.0:
        return qdot, 1.0
    return qdot / ratio, 1.0 / ratio


__all__ = [
    "ChainJoint",
    "KinematicChain",
    "URDFError",
    "UnreachablePoseError",
    "rpy_to_matrix",
    "scale_to_velocity_limits",
]
