"""Fixed-base robots in the PyBullet world: the gantry6 (Afma6-like), the xArm6 and the Franka Panda.

:class:`Robot` wraps one URDF body: the actuated joints on the chain from the base to the flange (indices,
names, position, velocity and effort limits), forward kinematics of the flange, the flange Jacobian and
inverse kinematics -- all from the URDF's :class:`~vsplan.kinematics.KinematicChain` (numpy; checked against
PyBullet's link states and ``calculateJacobian`` in ``tests/test_kinematics.py``) -- and velocity actuation,
``"kinematic"`` (joint positions integrated and reset: exact, no dynamics) or ``"dynamic"`` (PyBullet's velocity
motors with the URDF's effort limits, ``stepSimulation`` at >= 240 Hz, gravity as the world has it: the arm
lags and saturates like a real one).

Screw conventions follow :mod:`vsplan.geometry`: a screw ``(v, w)`` (m/s, rad/s) *expressed in a frame
a* is the velocity of the point at a's origin and the angular velocity, both in a's axes, and
``twist_transform(aMb)`` maps screws expressed in b to screws expressed in a.

Both modes are deterministic (PyBullet's solver is).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pybullet
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.errors import InvalidInputError, UnreachablePoseError
from vsplan.geometry import check_rigid, matrix_to_rotvec
from vsplan.kinematics import JacobianFrame, KinematicChain, scale_to_velocity_limits
from vsplan.planning.joint_limits import JointLimitPotential, null_space_avoidance
from vsplan.robot_models import ARMS, ROBOT_NAMES, ArmSpec, gantry6_urdf_path, resolve_urdf
from vsplan.sim.pbutil import pos_quat_to_pose, pose_to_pos_quat
from vsplan.sim.world import SimWorld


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
    max_effort : float
        Effort limit (N m or N), > 0: the dynamic actuation's maximum motor force.
    """

    index: int
    name: str
    kind: Literal["revolute", "prismatic"]
    lower: float
    upper: float
    max_velocity: float
    max_effort: float = float("inf")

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
    return np.concatenate([wMe_des[:3, 3] - wMe[:3, 3], matrix_to_rotvec(wMe_des[:3, :3] @ wMe[:3, :3].T)])


Actuation = Literal["kinematic", "dynamic"]
#: Accepted values of ``Robot.actuation`` (config key ``sim.actuation``).
ACTUATIONS: tuple[str, ...] = ("kinematic", "dynamic")
#: Lowest physics rate of the dynamic actuation (Hz): each control sub-step is split into at least
#: ``ceil(duration * MIN_PHYSICS_RATE_HZ)`` ``stepSimulation`` calls.
MIN_PHYSICS_RATE_HZ = 240.0
#: Gains of the dynamic joint drives (PyBullet's motor: unitless position and velocity error weights).
DRIVE_POSITION_GAIN = 0.1
DRIVE_VELOCITY_GAIN = 1.0
#: Largest joint speed (rad/s) of the redundant arms' null-space joint-limit avoidance.
NULL_SPACE_MAX_SPEED = 0.3
#: A dynamic joint closer than this to a position limit while commanded outwards is reported at the limit.
LIMIT_TOLERANCE = 1e-3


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
    actuation : {"kinematic", "dynamic"}
        How :meth:`step_joint_velocities` moves the joints (see the module docstring).
    home : array_like, shape (n,), optional
        Initial joint positions (default: zeros clipped into the limits).

    Attributes
    ----------
    body : int
        PyBullet body id.
    chain : KinematicChain
        The URDF chain base -> flange (numpy), with ``base_pose``.
    joints : tuple of JointInfo
        Actuated (revolute/prismatic) joints on that chain, base outwards. Other movable joints of the URDF
        (the Panda's fingers) are held at their positions at load.
    flange_index : int
        PyBullet link index of the flange.
    lower, upper, max_velocity, max_effort : ndarray, shape (n,)
        Joint limits (rad or m; rad/s or m/s; N m or N).
    """

    def __init__(
        self,
        world: SimWorld,
        urdf_path: str | Path,
        flange_link: str | None = None,
        base_pose: ArrayLike | None = None,
        name: str = "robot",
        actuation: Actuation = "kinematic",
        home: ArrayLike | None = None,
    ) -> None:
        if actuation not in ACTUATIONS:
            raise InvalidInputError(f"actuation must be one of {ACTUATIONS}, got {actuation!r}")
        self.world = world
        self.name = name
        self.actuation: Actuation = actuation
        self.urdf_path = resolve_urdf(urdf_path)
        c = world.client
        wMb = np.eye(4) if base_pose is None else check_rigid(base_pose, "base_pose")
        self.base_pose = wMb
        pos, quat = pose_to_pos_quat(wMb)
        self.body = int(c.loadURDF(str(urdf_path), pos, quat, useFixedBase=True))
        link_names: dict[str, int] = {}
        joint_by_name: dict[str, int] = {}
        self._other_movable: list[int] = []
        for j in range(c.getNumJoints(self.body)):
            info = c.getJointInfo(self.body, j)
            link_names[info[12].decode()] = j
            joint_by_name[info[1].decode()] = j
        if flange_link is None:
            self.flange_index = c.getNumJoints(self.body) - 1
            flange_name = c.getJointInfo(self.body, self.flange_index)[12].decode()
        else:
            if flange_link not in link_names:
                raise InvalidInputError(f"{name}: no link named '{flange_link}' in {urdf_path}")
            self.flange_index = link_names[flange_link]
            flange_name = flange_link
        self.chain = KinematicChain.from_urdf(self.urdf_path, flange_name, base_pose=wMb, name=name)
        joints: list[JointInfo] = []
        for cj in self.chain.joints:
            joints.append(
                JointInfo(joint_by_name[cj.name], cj.name, cj.kind, cj.lower, cj.upper, cj.max_velocity, cj.max_effort)
            )
        self.joints = tuple(joints)
        on_chain = {jt.index for jt in joints}
        for j in range(c.getNumJoints(self.body)):
            if j not in on_chain and c.getJointInfo(self.body, j)[2] != pybullet.JOINT_FIXED:
                self._other_movable.append(j)
        #: Where the other movable joints (the Panda's fingers) are held: their positions at load.
        self._other_rest = [float(c.getJointState(self.body, j)[0]) for j in self._other_movable]
        self.lower = self.chain.lower.copy()
        self.upper = self.chain.upper.copy()
        self.max_velocity = self.chain.max_velocity.copy()
        self.max_effort = self.chain.max_effort.copy()
        self.joint_potential = JointLimitPotential(self.lower, self.upper)
        self._q_ref = np.zeros(self.n_dof)
        if actuation == "dynamic":
            for jt in self.joints:  # PyBullet clamps motor velocities at maxJointVelocity (default 100 rad/s)
                c.changeDynamics(
                    self.body,
                    jt.index,
                    maxJointVelocity=jt.max_velocity,
                    jointDamping=0.0,
                    linearDamping=0.0,
                    angularDamping=0.0,
                )
        q0 = np.clip(np.zeros(self.n_dof), self.lower, self.upper) if home is None else self._check_q(home, "home")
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
        return self.chain.check_q(q, what)

    def set_joint_positions(self, q: ArrayLike, qdot: ArrayLike | None = None) -> None:
        """Reset the joints to ``q`` (rad or m), velocities to ``qdot`` (zero by default).

        The other movable joints (the Panda's fingers) are reset to their positions at load, at rest, so that
        a reset restores the whole state: a run after a reset does not depend on the runs before it (the
        fingers crept 1.7e-4 m per run under dynamic actuation, and a sweep's outcome depended on the order of
        its methods: tests/test_sim_robots.py). In ``"dynamic"`` actuation the velocity motors are re-armed
        to hold ``qdot`` (the robot does not fall under gravity before the next command).
        """
        q = self._check_q(q)
        v = np.zeros(self.n_dof) if qdot is None else self._check_q(qdot, "qdot")
        c = self.world.client
        for jt, qi, vi in zip(self.joints, q, v, strict=True):
            c.resetJointState(self.body, jt.index, float(qi), float(vi))
        for j, qj in zip(self._other_movable, self._other_rest, strict=True):
            c.resetJointState(self.body, j, qj, 0.0)
        self._q_ref = q.copy()
        if self.actuation == "dynamic":
            self._command(v)

    def _command(self, qdot: Array) -> None:
        """Joint drives at velocity ``qdot`` along the reference ``_q_ref``, the URDF's effort limits; other
        movable joints held at their positions at load.

        Each joint's motor is PyBullet's constraint motor ``kp (q_ref - q) + kv (qdot - qdot_measured)``
        (:data:`DRIVE_POSITION_GAIN`, :data:`DRIVE_VELOCITY_GAIN`) with the force bounded by the URDF's
        effort: a velocity-commanded servo drive whose position loop rejects gravity's sag, as a real arm's
        joint controller does (a pure velocity motor drifts by ~1e-3 rad/s under gravity, measured on both
        arms, which leaves a 0.8 px steady-state error at 640x480).
        """
        c = self.world.client
        c.setJointMotorControlArray(
            self.body,
            self.joint_indices,
            pybullet.POSITION_CONTROL,
            targetPositions=self._q_ref.tolist(),
            targetVelocities=qdot.tolist(),
            forces=self.max_effort.tolist(),
            positionGains=[DRIVE_POSITION_GAIN] * self.n_dof,
            velocityGains=[DRIVE_VELOCITY_GAIN] * self.n_dof,
        )
        if self._other_movable:
            c.setJointMotorControlArray(
                self.body,
                self._other_movable,
                pybullet.POSITION_CONTROL,
                targetPositions=self._other_rest,
                forces=[100.0] * len(self._other_movable),
            )

    def joint_state(self) -> tuple[Array, Array]:
        """Joint positions and velocities, each shape (n,) (rad or m; rad/s or m/s)."""
        states = self.world.client.getJointStates(self.body, self.joint_indices)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def joint_positions(self) -> Array:
        """Joint positions, shape (n,)."""
        return self.joint_state()[0]

    def within_limits(self, q: ArrayLike, tol: float = 1e-9) -> bool:
        """Whether every joint of ``q`` is inside its position limits (within ``tol``)."""
        return self.chain.within_limits(q, -tol)

    def joint_margins(self, q: ArrayLike | None = None) -> Array:
        """Distance of each joint to its nearest limit (rad or m), shape (n,), at ``q`` or the current state."""
        return self.chain.margins(self.joint_positions() if q is None else q)

    # ------------------------------------------------------------- kinematics
    def pybullet_flange_pose(self) -> Array:
        """``wMe`` from PyBullet's link state at the current joints (single precision; for tests)."""
        ls = self.world.client.getLinkState(self.body, self.flange_index, computeForwardKinematics=True)
        return pos_quat_to_pose(ls[4], ls[5])

    def pybullet_jacobian(self) -> Array:
        """PyBullet's ``calculateJacobian`` of the flange origin at the current joints, shape (6, n).

        Measured: the rows (linear, angular) are expressed in the robot's *base* axes, not the world's
        (identical when the base is not rotated), and the point ``[0, 0, 0]`` is the URDF link frame origin
        (not the centre of mass). ``tests/test_kinematics.py`` checks
        ``blockdiag(wRb, wRb) @ pybullet_jacobian() == jacobian(frame="mixed")``.
        """
        c = self.world.client
        n_all = len(c.getJointStates(self.body, self.joint_indices + self._other_movable))
        q_all = [s[0] for s in c.getJointStates(self.body, sorted(self.joint_indices + self._other_movable))]
        zeros = [0.0] * n_all
        lin, ang = c.calculateJacobian(self.body, self.flange_index, [0.0, 0.0, 0.0], q_all, zeros, zeros)
        cols = [sorted(self.joint_indices + self._other_movable).index(i) for i in self.joint_indices]
        return np.vstack([np.asarray(lin, dtype=float)[:, cols], np.asarray(ang, dtype=float)[:, cols]])

    def flange_pose(self, q: ArrayLike | None = None) -> Array:
        """Forward kinematics ``wMe``, shape (4, 4) (m), at ``q`` or at the current state."""
        return self.chain.fk(self.joint_positions() if q is None else q)

    def jacobian(self, q: ArrayLike | None = None, frame: JacobianFrame = "world") -> Array:
        """Flange Jacobian ``dT/dq``, shape (6, n) (:meth:`vsplan.kinematics.KinematicChain.jacobian`).

        Parameters
        ----------
        q : array_like, shape (n,), optional
            Joint positions (rad or m); current state by default.
        frame : {"world", "flange", "mixed"}
            How the flange screw ``T = (v, w)`` (m/s, rad/s) is expressed:

            - ``"world"``: in the world frame, as :func:`vsplan.geometry.twist_transform` defines it
              (``v`` = velocity of the point at the world origin): ``wJ = twist_transform(wMe) @ eJ``.
            - ``"flange"``: in the flange frame, ``eJ`` (what a camera screw maps to through ``eMc``).
            - ``"mixed"``: velocity of the flange origin and angular velocity, both in world axes:
              ``[[wRe, 0], [0, wRe]] @ eJ``.
        """
        if frame not in ("world", "flange", "mixed"):
            raise InvalidInputError(f"frame must be 'world', 'flange' or 'mixed', got {frame!r}")
        return self.chain.jacobian(self.joint_positions() if q is None else q, frame)

    # --------------------------------------------------------------------- IK
    def solve_ik(
        self,
        wMe_desired: ArrayLike,
        q0: ArrayLike | None = None,
        tol_position: float = 1e-4,
        tol_rotation: float = 1e-4,
        max_iter: int = 60,
        n_random_starts: int = 8,
        seed: int = 0,
        margin: float = 0.0,
    ) -> Array:
        """Joint positions reaching the flange pose ``wMe_desired`` with every joint ``margin`` inside its limits.

        :meth:`vsplan.kinematics.KinematicChain.ik` (numpy; starts ``q0`` -- default the current joints --,
        mid-range and ``n_random_starts`` seeded random configurations); then revolute joints are shifted by
        multiples of 2 pi into their limits, closest to ``q0``. The robot state is left unchanged.

        Parameters
        ----------
        wMe_desired : array_like, shape (4, 4)
            Desired flange pose in the world (m).
        q0 : array_like, shape (n,), optional
            Preferred configuration (rad or m).
        tol_position, tol_rotation : float
            Acceptance tolerances (m, rad).
        margin : float
            Required distance to every joint limit (rad or m).

        Returns
        -------
        ndarray, shape (n,)

        Raises
        ------
        UnreachablePoseError
            If no start reaches the pose within the tolerances inside the (shrunk) joint limits; the message
            names the pose and the best residual.
        NotRigidError
            If ``wMe_desired`` is not a rigid transform.
        """
        wMe_des = check_rigid(wMe_desired, "wMe_desired")
        q_ref = self.joint_positions() if q0 is None else self._check_q(q0, "q0")
        try:
            q = self.chain.ik(
                wMe_des,
                q0=q_ref,
                margin=margin,
                tol_position=tol_position,
                tol_rotation=tol_rotation,
                max_iter=max_iter,
                n_random_starts=n_random_starts,
                seed=seed,
            )
        except UnreachablePoseError as exc:
            raise UnreachablePoseError(f"{self.name}: flange pose wMe={describe_pose(wMe_des)}: {exc}") from None
        return self._wrap_into_limits(q, q_ref, margin)

    def solve_ik_from(self, wMe_desired: ArrayLike, q_from: ArrayLike, margin: float = 0.0) -> Array:
        """Joints at ``wMe_desired`` connected to ``q_from`` by the straight flange path
        (:meth:`vsplan.kinematics.KinematicChain.ik_continuation`), else :meth:`solve_ik` from ``q_from``.

        A robot moving from ``q_from`` to the pose ends in that configuration (branch and turn of every
        revolute joint); an independent IK solution may differ by 2 pi on a joint and put the motion
        through a limit.
        """
        try:
            return self.chain.ik_continuation(wMe_desired, q_from, margin=margin)
        except UnreachablePoseError:
            return self.solve_ik(wMe_desired, q0=q_from, margin=margin)

    def _wrap_into_limits(self, q: Array, q_ref: Array, margin: float) -> Array:
        """Shift revolute joints by multiples of 2 pi inside their (shrunk) limits, closest to ``q_ref``."""
        q = q.copy()
        for i, jt in enumerate(self.joints):
            if jt.kind != "revolute":
                continue
            cands = q[i] + 2.0 * np.pi * np.arange(-3, 4)
            ok = (cands >= jt.lower + margin - 1e-12) & (cands <= jt.upper - margin + 1e-12)
            if np.any(ok):
                cc = cands[ok]
                q[i] = cc[np.argmin(np.abs(cc - q_ref[i]))]
        return q

    # -------------------------------------------------------------- actuation
    def joint_velocities_for(self, eT: ArrayLike, damping: float) -> Array:
        r"""Joint velocities realizing the flange screw ``eT`` (flange frame, m/s and rad/s), shape (n,).

        .. math:: \dot q = {}^eJ^T ({}^eJ\,{}^eJ^T + \lambda^2 I)^{-1}\, {}^eT
                  \; - \; (I - {}^eJ^+\,{}^eJ)\, k \nabla V_q(q)

        The first term is the damped least-squares inverse of the flange Jacobian; the second, for a
        redundant arm (n > 6) only, moves the joints away from their limits in the null space of the task
        (the joint-limit potential of :mod:`vsplan.planning.joint_limits`, the same rule the planner uses),
        at most :data:`NULL_SPACE_MAX_SPEED` rad/s, so the camera screw is unchanged.
        """
        eJ = self.jacobian(frame="flange")
        qdot = damped_least_squares(eJ, eT, damping)
        if self.n_dof > 6:
            q = self.joint_positions()
            z = null_space_avoidance(eJ, self.joint_potential.gradient(q), 1.0)
            zmax = float(np.max(np.abs(z)))
            if zmax > NULL_SPACE_MAX_SPEED:
                z *= NULL_SPACE_MAX_SPEED / zmax
            qdot = qdot + z
        return qdot

    def scale_to_velocity_limits(self, qdot: ArrayLike) -> tuple[Array, bool]:
        """Scale ``qdot`` uniformly (direction kept) so every ``|qdot_i| <= max_velocity_i``.

        Returns
        -------
        qdot_scaled : ndarray, shape (n,)
        saturated : bool
            Whether a scale < 1 was applied.
        """
        qdot = self._check_q(qdot, "qdot")
        scaled, scale = scale_to_velocity_limits(qdot, self.max_velocity)
        return scaled, scale < 1.0

    def step_joint_velocities(self, qdot: ArrayLike, duration: float) -> tuple[Array, Array, str | None]:
        """Move the joints at ``qdot`` for ``duration`` seconds.

        ``"kinematic"``: ``q += qdot duration`` exactly, a joint that would pass a position limit stops at it.
        ``"dynamic"``: the joint drives get ``qdot`` (max force = the URDF's effort, see :meth:`_command`) and
        the physics runs ``ceil(duration * 240)`` steps of ``duration / n`` seconds
        (:meth:`SimWorld.physics_steps`); inertia, gravity, the effort limits and PyBullet's joint-limit
        constraints decide the motion.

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
            Mean achieved velocities over ``duration`` (zero on a joint stopped at a limit).
        joint_limit : str or None
            E.g. ``"joint 'y' at upper limit 0.8 m"`` for the first joint at a limit, else ``None``.
        """
        qdot = self._check_q(qdot, "qdot")
        if not (duration > 0):
            raise InvalidInputError(f"duration must be > 0 s, got {duration}")
        q = self.joint_positions()
        if self.actuation == "dynamic":
            n = self.world.physics_steps(duration, MIN_PHYSICS_RATE_HZ)
            h = duration / n
            for _ in range(n):
                self._q_ref = np.clip(self._q_ref + qdot * h, self.lower, self.upper)
                self._command(qdot)
                self.world.step()
            q_new = self.joint_positions()
            tol = LIMIT_TOLERANCE
        else:
            q_new = q + qdot * duration
            tol = 0.0
        hit: str | None = None
        for i, jt in enumerate(self.joints):
            if q_new[i] >= jt.upper - tol and qdot[i] > 0:
                hit = hit or f"joint '{jt.name}' at upper limit {jt.upper:.4g} {jt.unit}"
            elif q_new[i] <= jt.lower + tol and qdot[i] < 0:
                hit = hit or f"joint '{jt.name}' at lower limit {jt.lower:.4g} {jt.unit}"
        q_new = np.clip(q_new, self.lower, self.upper)
        qdot_eff = (q_new - q) / duration
        if self.actuation == "kinematic":
            self.set_joint_positions(q_new, qdot_eff)
        return q_new, qdot_eff, hit


def _hide(world: SimWorld, robot: Robot) -> None:
    """Make every link transparent to the renderer (the arm never appears in images)."""
    c = world.client
    for link in range(-1, c.getNumJoints(robot.body)):
        c.changeVisualShape(robot.body, link, rgbaColor=[0.0, 0.0, 0.0, 0.0])


def load_gantry6(world: SimWorld, base_pose: ArrayLike | None = None, actuation: Actuation = "kinematic") -> Robot:
    """The 6-DOF gantry (3 prismatic + 3 revolute wrist) of ``assets/gantry6.urdf``, flange ``flange``."""
    return Robot(
        world, gantry6_urdf_path(), flange_link="flange", base_pose=base_pose, name="gantry6", actuation=actuation
    )


def load_arm(
    world: SimWorld,
    name: str,
    base_pose: ArrayLike | None = None,
    visible: bool = True,
    actuation: Actuation = "kinematic",
) -> Robot:
    """An arm of :data:`ARMS` (``"xarm6"``, ``"panda"``) from ``pybullet_data``, fixed base, at its home pose.

    Parameters
    ----------
    visible : bool
        ``False`` makes every link transparent to the renderer (the arm never appears in images).
    """
    if name not in ARMS:
        raise InvalidInputError(f"unknown arm {name!r}; expected one of {tuple(ARMS)}")
    spec = ARMS[name]
    robot = Robot(
        world,
        spec.urdf,
        flange_link=spec.flange_link,
        base_pose=base_pose,
        name=name,
        actuation=actuation,
        home=spec.home,
    )
    if not visible:
        _hide(world, robot)
    return robot


def load_xarm6(
    world: SimWorld, base_pose: ArrayLike | None = None, visible: bool = True, actuation: Actuation = "kinematic"
) -> Robot:
    """The xArm6 of ``pybullet_data`` (``xarm/xarm6_robot.urdf``), flange = last link (``link6``)."""
    return load_arm(world, "xarm6", base_pose, visible, actuation)


def load_panda(
    world: SimWorld, base_pose: ArrayLike | None = None, visible: bool = True, actuation: Actuation = "kinematic"
) -> Robot:
    """The Franka Panda of ``pybullet_data`` (``franka_panda/panda.urdf``), 7 joints, flange ``panda_link8``.

    The fingers are not part of the chain; they are held at their positions at load (open, 0 m).
    """
    return load_arm(world, "panda", base_pose, visible, actuation)


def load_robot(
    world: SimWorld,
    name: str,
    base_pose: ArrayLike | None = None,
    visible: bool = True,
    actuation: Actuation = "kinematic",
) -> Robot:
    """Load a robot by name: ``"gantry"``/``"gantry6"``, ``"xarm6"`` or ``"panda"``."""
    if name in ("gantry", "gantry6"):
        return load_gantry6(world, base_pose, actuation)
    if name in ARMS:
        return load_arm(world, name, base_pose, visible=visible, actuation=actuation)
    raise InvalidInputError(f"unknown robot {name!r}; expected one of {ROBOT_NAMES}")


__all__ = [
    "ACTUATIONS",
    "ARMS",
    "ArmSpec",
    "JointInfo",
    "Robot",
    "UnreachablePoseError",
    "damped_least_squares",
    "gantry6_urdf_path",
    "load_arm",
    "load_gantry6",
    "load_panda",
    "load_robot",
    "load_xarm6",
]
