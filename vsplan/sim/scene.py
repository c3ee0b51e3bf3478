"""The paper's scene (Mezouar & Chaumette 2000, sec. 5; docs/paper_case.md) in PyBullet.

World z up; the table is the plane ``z ~ 0`` (a uniform dark background, or a quad with
``table=True``); the target plate lies on it face up, its marks in the
plane ``z = 0``; the goal camera sits ``goal_distance`` above the target looking straight down, so that
``gMo = [I | (0, 0, goal_distance)]``; the initial camera pose is ``wMi = wMg gMi`` with
``gMi = [exp([u theta]_x) | -t]`` (the reading of docs/DESIGN.md that keeps the target in the initial image).

Every parameter is an argument so that configuration files can drive the scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import TracebackType

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.camera import Intrinsics
from vsplan.cases import initial_pose_from_displacement
from vsplan.config import default_focal_px
from vsplan.errors import InvalidInputError, InvalidTargetError
from vsplan.geometry import check_rigid, inv_pose, make_pose, rotvec_to_matrix
from vsplan.sim.bullet_plant import BulletPlant
from vsplan.sim.fiducial_target import FiducialTarget
from vsplan.sim.robots import ARMS, ROBOT_NAMES, Robot, UnreachablePoseError, load_robot
from vsplan.sim.target import PlanarTarget, square_marks
from vsplan.sim.world import EARTH_GRAVITY, SimWorld
from vsplan.vision.fiducials import MarkerSpec, marker_corners

#: Goal camera orientation in the world: optical z down, x along world x, y along -world y.
W_R_GOAL = np.diag([1.0, -1.0, -1.0])

#: Default hand-eye transform: camera 6 cm in front of the flange, 3 cm off-axis, turned 90 deg about z.
DEFAULT_EMC = make_pose(rotvec_to_matrix([0.0, 0.0, np.pi / 2]), [0.03, 0.0, 0.06])

#: xArm6 base position (world, m) relative to the target (``vsplan.sim.robots.ARMS``).
XARM6_BASE_OFFSET = ARMS["xarm6"].base_offset

#: Margin to every joint limit (rad) of the arms' initial and goal configurations (IK): the servo starts
#: and ends with room on every joint. The gantry's joints (m and rad) get none.
ARM_JOINT_MARGIN = 0.15


@dataclass
class PaperScene:
    """Everything :func:`build_paper_scene` built.

    Attributes
    ----------
    world : SimWorld
    robot : Robot
    target : PlanarTarget or FiducialTarget
    intrinsics : Intrinsics
        True camera intrinsics.
    eMc : ndarray, shape (4, 4)
        Hand-eye transform (m).
    wMc_goal, wMc_init : ndarray, shape (4, 4)
        Goal (desired) and initial camera poses in the world (m).
    q_goal, q_init : ndarray, shape (n,)
        Joint positions reaching them (IK, checked).
    table_id : int or None
        PyBullet body id of the table, if one was added.
    """

    world: SimWorld
    robot: Robot
    target: PlanarTarget | FiducialTarget
    intrinsics: Intrinsics
    eMc: Array
    wMc_goal: Array
    wMc_init: Array
    q_goal: Array
    q_init: Array
    table_id: int | None

    @property
    def wMo(self) -> Array:
        """Target pose in the world, shape (4, 4)."""
        return self.target.wMo.copy()

    @property
    def oP(self) -> Array:
        """Mark centres in the object frame, shape (N, 3) (m)."""
        return self.target.oP.copy()

    @property
    def gMo(self) -> Array:
        """Target pose in the goal camera frame (``[I | (0, 0, d)]`` for the paper case)."""
        return inv_pose(self.wMc_goal) @ self.target.wMo

    @property
    def gMi(self) -> Array:
        """Initial camera pose in the goal camera frame."""
        return inv_pose(self.wMc_goal) @ self.wMc_init

    def make_plant(self, **kwargs: object) -> BulletPlant:
        """A :class:`BulletPlant` on this scene (keyword arguments forwarded), robot left where it is."""
        return BulletPlant(self.world, self.robot, self.target, self.intrinsics, self.eMc, **kwargs)  # type: ignore[arg-type]

    def close(self) -> None:
        """Disconnect the simulation."""
        self.world.close()

    def __enter__(self) -> PaperScene:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 1.0, 0.0)) -> Array:
    """Optical camera pose ``wMc`` (4, 4) at ``eye`` (m) with its z axis towards ``target`` (m).

    The image's ``-y`` (up in the image) is as close as possible to ``up``; ``up`` must not be parallel
    to the viewing direction.
    """
    eye = np.asarray(eye, dtype=float).reshape(3)
    z = np.asarray(target, dtype=float).reshape(3) - eye
    if np.linalg.norm(z) < 1e-12:
        raise InvalidInputError("look_at: eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float).reshape(3))
    if np.linalg.norm(x) < 1e-9:
        raise InvalidInputError("look_at: up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    return make_pose(np.column_stack([x, np.cross(z, x), z]), eye)


def paper_camera_poses(
    target_position: ArrayLike = (0.0, 0.0, 0.0),
    goal_distance: float = 0.4,
    translation: ArrayLike = (0.3, 0.55, 0.12),
    thetau_deg: ArrayLike = (28.0, 78.0, 147.0),
) -> tuple[Array, Array, Array]:
    """World poses ``wMo``, ``wMc_goal``, ``wMc_init`` of the paper's case (no simulator involved).

    Parameters
    ----------
    target_position : array_like, shape (3,)
        World position of the target frame origin (m); the marks lie in the horizontal plane there.
    goal_distance : float
        Height of the goal camera above the target (m).
    translation : array_like, shape (3,)
        ``t`` of the paper (m); ``g t_i = -t``.
    thetau_deg : array_like, shape (3,)
        ``u theta`` of ``gRi`` (degrees).
    """
    if not (np.isfinite(goal_distance) and goal_distance > 0):
        raise InvalidInputError(f"goal_distance must be > 0 m, got {goal_distance}")
    p = np.asarray(target_position, dtype=float).reshape(3)
    wMg = make_pose(W_R_GOAL, p + np.array([0.0, 0.0, goal_distance]))
    gMo = make_pose(np.eye(3), [0.0, 0.0, goal_distance])
    gMi = initial_pose_from_displacement(
        np.asarray(translation, dtype=float).reshape(3), np.asarray(thetau_deg, dtype=float).reshape(3)
    )
    return wMg @ gMo, wMg, wMg @ gMi


def build_paper_scene(
    width: int = 640,
    height: int = 480,
    fx: float | None = None,
    fy: float | None = None,
    u0: float | None = None,
    v0: float | None = None,
    target_side: float = 0.15,
    disk_radius: float = 0.012,
    goal_distance: float = 0.4,
    marks: ArrayLike | None = None,
    target_tilt_deg: ArrayLike = (0.0, 0.0),
    translation: ArrayLike = (0.3, 0.55, 0.12),
    thetau_deg: ArrayLike = (28.0, 78.0, 147.0),
    robot: str = "gantry",
    eMc: ArrayLike | None = None,
    robot_base: ArrayLike | None = None,
    target_position: ArrayLike = (0.0, 0.0, 0.0),
    robot_visible: bool = False,
    table: bool = False,
    time_step: float = 1.0 / 240.0,
    actuation: str = "kinematic",
    joint_margin: float | None = None,
    marker: MarkerSpec | None = None,
) -> PaperScene:
    """Build the paper's scene: world, table, target, robot at the goal pose, and both camera poses.

    Parameters
    ----------
    width, height : int
        Image size (px).
    fx, fy, u0, v0 : float, optional
        Intrinsics (px); default ``fx = fy =`` :func:`vsplan.config.default_focal_px` ``(width)``
        (the camera config's default) and the principal point ``(width / 2, height / 2)``.
    target_side : float
        Side of the square of disk centres (m).
    disk_radius : float
        m.
    goal_distance : float
        Goal camera height above the target (m).
    marks : array_like, shape (N, 2) or (N, 3), optional
        Mark centres in the object frame (m), N >= 4 coplanar; default the square of side ``target_side``.
    target_tilt_deg : array_like, shape (2,)
        Rotation of the plate about its own x then y axis (deg), about the target origin; the goal camera
        is not moved, so the desired view is no longer fronto-parallel.
    translation, thetau_deg : array_like, shape (3,)
        The paper's displacement ``t`` (m) and ``u theta`` (deg), read as ``gMi = [exp(u theta) | -t]``.
    robot : {"gantry", "gantry6", "xarm6", "panda"}
    eMc : array_like, shape (4, 4), optional
        Hand-eye transform; :data:`DEFAULT_EMC` by default.
    robot_base : array_like, shape (4, 4), optional
        Robot base pose in the world. Default: the gantry centred between the two camera positions;
        an arm at ``target_position + ARMS[robot].base_offset``.
    target_position : array_like, shape (3,)
        World position of the target frame (m).
    robot_visible : bool
        Render the xArm6's links (the gantry has no visual geometry).
    table : bool
        Add a 40 m table quad under the plate. Off by default: the renderer's uniform dark background
        (:class:`~vsplan.sim.rendering.Renderer`) looks the same to the vision and renders ~4x faster.
    time_step : float
        Physics time step (s).
    actuation : {"kinematic", "dynamic"}
        How the robot moves (:class:`~vsplan.sim.robots.Robot`); ``"dynamic"`` turns gravity on.
    joint_margin : float, optional
        Margin to every joint limit of ``q_goal`` and ``q_init`` (rad or m); default
        :data:`ARM_JOINT_MARGIN` for an arm, 0 for the gantry.
    marker : MarkerSpec, optional
        A fiducial target instead of disks: one marker of side ``target_side`` (``marks`` must be None).

    Returns
    -------
    PaperScene
        The robot is left at ``q_goal``.

    Raises
    ------
    UnreachablePoseError
        If the robot cannot reach one of the two camera poses (the message says which).
    """
    if marker is not None and marks is not None:
        raise InvalidInputError("a marker target's features are its corners: give target_side, not marks")
    focal = default_focal_px(width)
    intr = Intrinsics(
        fx=focal if fx is None else float(fx),
        fy=focal if fy is None else float(fy),
        u0=width / 2.0 if u0 is None else float(u0),
        v0=height / 2.0 if v0 is None else float(v0),
        width=int(width),
        height=int(height),
    )
    wMo, wMc_goal, wMc_init = paper_camera_poses(target_position, goal_distance, translation, thetau_deg)
    tilt = np.deg2rad(np.asarray(target_tilt_deg, dtype=float).reshape(2))
    if np.any(tilt != 0):
        tilt_R = rotvec_to_matrix([tilt[0], 0.0, 0.0]) @ rotvec_to_matrix([0.0, tilt[1], 0.0])
        wMo = wMo @ make_pose(tilt_R, np.zeros(3))
    oP = square_marks(target_side) if marks is None else marks
    return build_scene(intr, oP, disk_radius, wMo, wMc_goal, wMc_init, robot=robot, eMc=eMc, robot_base=robot_base,
                       robot_visible=robot_visible, table=table, time_step=time_step, actuation=actuation,
                       joint_margin=joint_margin, marker=marker)  # fmt: skip


def build_scene(
    intrinsics: Intrinsics,
    marks: ArrayLike,
    disk_radius: float,
    wMo: ArrayLike,
    wMc_goal: ArrayLike,
    wMc_init: ArrayLike,
    *,
    robot: str = "gantry",
    eMc: ArrayLike | None = None,
    robot_base: ArrayLike | None = None,
    robot_visible: bool = False,
    table: bool = False,
    time_step: float = 1.0 / 240.0,
    actuation: str = "kinematic",
    joint_margin: float | None = None,
    marker: MarkerSpec | None = None,
) -> PaperScene:
    """Build a scene in PyBullet: world, target at ``wMo``, robot reaching both camera poses.

    The one scene builder: :func:`build_paper_scene` (the pipeline) and the rendered sweep backend
    (:class:`vsplan.sweep.backends.RenderedBackend`) compute their poses and call it.

    Parameters
    ----------
    intrinsics : Intrinsics
        True camera.
    marks : array_like, shape (N, 2) or (N, 3)
        Mark centres in the object frame (m), N >= 4 coplanar.
    disk_radius : float
        m.
    wMo, wMc_goal, wMc_init : array_like, shape (4, 4)
        Target, goal camera and initial camera poses in the world (m).
    robot : {"gantry", "gantry6", "xarm6", "panda"}
    eMc : array_like, shape (4, 4), optional
        Hand-eye transform; :data:`DEFAULT_EMC` by default.
    robot_base : array_like, shape (4, 4), optional
        Robot base pose in the world. Default: the gantry centred between the two camera positions (on
        the floor); an arm at the target's position + ``ARMS[robot].base_offset``.
    robot_visible, table, time_step, actuation, joint_margin
        See :func:`build_paper_scene`.
    marker : MarkerSpec, optional
        A :class:`~vsplan.sim.fiducial_target.FiducialTarget` instead of disks: ``marks`` must then be the
        marker's corners (:func:`~vsplan.vision.fiducials.marker_corners` of a side ``s``); ``disk_radius``
        is unused.

    Returns
    -------
    PaperScene
        The robot is left at ``q_goal``.

    Raises
    ------
    UnreachablePoseError
        If the robot cannot reach one of the two camera poses (the message says which).
    InvalidTargetError
        Marks that make no target (:func:`~vsplan.sim.target.validate_marks`), or, with ``marker``, that are
        not a marker's corners.
    """
    if robot not in ROBOT_NAMES:
        raise InvalidInputError(f"unknown robot {robot!r}; expected one of {ROBOT_NAMES}")
    eMc_ = DEFAULT_EMC.copy() if eMc is None else check_rigid(eMc, "eMc").copy()
    wMo = check_rigid(wMo, "wMo")
    wMc_goal = check_rigid(wMc_goal, "wMc_goal")
    wMc_init = check_rigid(wMc_init, "wMc_init")
    intr = intrinsics
    if robot_base is None:
        if robot in ARMS:
            base_t = wMo[:3, 3] + np.asarray(ARMS[robot].base_offset)
        else:
            mid = 0.5 * (wMc_goal[:3, 3] + wMc_init[:3, 3])
            base_t = np.array([mid[0], mid[1], 0.0])
        wMb = make_pose(np.eye(3), base_t)
    else:
        wMb = check_rigid(robot_base, "robot_base")
    margin = (ARM_JOINT_MARGIN if robot in ARMS else 0.0) if joint_margin is None else float(joint_margin)
    world = SimWorld(time_step=time_step, gravity=EARTH_GRAVITY if actuation == "dynamic" else (0.0, 0.0, 0.0))
    try:
        target = (
            PlanarTarget(world, marks, disk_radius, wMo)
            if marker is None
            else _marker_target(world, marks, marker, wMo)
        )
        table_id = None
        if table:
            table_top = float(wMo[2, 3]) - target.plate_gap - target.plate_thickness - 0.001
            table_id = world.add_table(top_z=table_top)
        rob = load_robot(world, robot, base_pose=wMb, visible=robot_visible, actuation=actuation)  # type: ignore[arg-type]
        eMc_inv = inv_pose(eMc_)
        try:
            q_goal = rob.solve_ik(wMc_goal @ eMc_inv, margin=margin)
        except UnreachablePoseError as exc:
            raise UnreachablePoseError(f"desired camera pose is outside the {robot}'s workspace: {exc}") from None
        try:
            # an arm starts in the configuration its motion to the goal ends from (robots.Robot.solve_ik_from)
            q_init = (rob.solve_ik_from(wMc_init @ eMc_inv, q_goal, margin=margin) if robot in ARMS
                      else rob.solve_ik(wMc_init @ eMc_inv, q0=q_goal, margin=margin))  # fmt: skip
        except UnreachablePoseError as exc:
            raise UnreachablePoseError(f"initial camera pose is outside the {robot}'s workspace: {exc}") from None
        rob.set_joint_positions(q_goal)
    except BaseException:
        world.close()
        raise
    return PaperScene(world, rob, target, intr, eMc_, wMc_goal, wMc_init, q_goal, q_init, table_id)


def _marker_target(world: SimWorld, marks: ArrayLike, marker: MarkerSpec, wMo: Array) -> FiducialTarget:
    """The :class:`FiducialTarget` whose corners are ``marks`` (4, 2 or 3), checked to be a marker's corners."""
    P = np.asarray(marks, dtype=float)
    P = np.column_stack([P, np.zeros(len(P))]) if P.ndim == 2 and P.shape[1] == 2 else P
    side = float(np.linalg.norm(P[1] - P[0])) if P.shape == (4, 3) else 0.0
    if side <= 0 or not np.allclose(P, marker_corners(side), rtol=0.0, atol=1e-9 * max(side, 1.0)):
        raise InvalidTargetError(f"a marker target's features are its four corners (-s/2, -s/2), (s/2, -s/2), "
                                 f"(s/2, s/2), (-s/2, s/2); got marks of shape {P.shape}")  # fmt: skip
    return FiducialTarget(world, side, wMo, marker)
