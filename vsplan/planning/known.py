"""Known-target planner (sec. 2): pose from the two images, path in ``Upsilon = [gtc, u theta]``."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.camera import interaction_matrix_pixels
from vsplan.errors import DegenerateGeometryError, InvalidInputError, PointBehindCameraError
from vsplan.geometry import (
    M_upsilon,
    check_rigid,
    inv_pose,
    make_pose,
    matrix_to_rotvec,
    rotvec_to_matrix,
    seq_matmul,
)
from vsplan.planning.core import PlannerOptions, build_result, stack_poses
from vsplan.planning.fast import Implementation, check_implementation
from vsplan.planning.global_search import SearchOptions
from vsplan.planning.inputs import as_points, validate_views
from vsplan.planning.joint_limits import JointLimitSettings
from vsplan.planning.kinds import KNOWN
from vsplan.planning.occlusion import occlusion_potential
from vsplan.planning.result import PlanResult
from vsplan.planning.strategy import Strategy, check_strategy, plan_path


def estimate_pose(model_points: Array, s: Array, K: Array, name: str = "view") -> Array:
    r"""Pose ``cMo`` (4, 4) of the target from its image (pose estimation, [3] in the paper).

    Coplanar models use ``cv2.SOLVEPNP_IPPE`` (both solutions), others ``cv2.SOLVEPNP_SQPNP``; the solutions are
    taken in the order of their reprojection error and refined by Levenberg-Marquardt (``cv2.solvePnPRefineLM``);
    the first refined pose with every model point in front of the camera is kept.

    A coplanar model's pose ``(R, t)`` with the points behind the camera has a twin in front that images them
    identically, the point reflection through the camera centre ``cP_j -> -cP_j``: with ``n`` the model plane's
    unit normal, ``o = (n^T oP_j) n`` its point nearest the origin and ``Q = 2 n n^T - I`` the half turn about
    ``n`` (``Q (oP_j - o) = -(oP_j - o)``),

    .. math:: -({}^c\mathbf{R}_o\,{}^o\mathbf{P}_j + \mathbf{t}) = ({}^c\mathbf{R}_o \mathbf{Q})\,{}^o\mathbf{P}_j
              - \mathbf{t} - 2\,{}^c\mathbf{R}_o\,\mathbf{o}:

    the plate seen from its back. A noisy image of a plate seen nearly edge-on is often fitted best from that
    side (the quadrilateral's orientation flipped by the noise) and the solvers then return only poses behind
    the camera. Then each solution's twin is refined and the one of least reprojection error kept: the in-front
    pose that fits the image as well, past edge-on by about the noise (measured: docs/DESIGN.md, hazards).

    Raises
    ------
    DegenerateGeometryError
        Collinear model points, or no solution.
    """
    obj = np.ascontiguousarray(model_points, dtype=np.float64)
    img = np.ascontiguousarray(s, dtype=np.float64)
    centred = obj - obj.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] < 1e-9 * max(sv[0], 1e-12):
        raise DegenerateGeometryError("model_points are collinear")
    planar = sv[2] < 1e-9 * sv[0]
    flag = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, K, None, flags=flag)
    if n == 0:
        raise DegenerateGeometryError(f"{name}: pose estimation found no solution")
    order = np.argsort(np.asarray(errs).reshape(-1), kind="stable")
    refined = []
    for i in order:
        M = _refine(obj, img, K, rvecs[i], tvecs[i])
        if _in_front(obj, M):
            return M
        refined.append(M)
    if planar:  # the twins through the camera centre (docstring), refined: the one of least reprojection error
        n_o = np.linalg.svd(centred)[2][2]
        o = float(n_o @ obj.mean(axis=0)) * n_o
        Q = 2.0 * np.outer(n_o, n_o) - np.eye(3)
        twins = [_refine(obj, img, K, cv2.Rodrigues(M[:3, :3] @ Q)[0], -M[:3, 3] - 2.0 * M[:3, :3] @ o)
                 for M in refined]  # fmt: skip
        front = [M for M in twins if _in_front(obj, M)]
        if front:
            return min(front, key=lambda M: _reprojection_sq(obj, img, K, M))
    return refined[0]  # every point behind the camera: the caller reports it


def _refine(obj: Array, img: Array, K: Array, rvec: Array, tvec: Array) -> Array:
    """``cv2.solvePnPRefineLM`` of ``obj`` (N, 3) m onto ``img`` (N, 2) px from ``(rvec, tvec)``: ``cMo`` (4, 4)."""
    r, t = cv2.solvePnPRefineLM(obj, img, K, None, np.array(rvec, dtype=float).reshape(3, 1),
                                np.array(tvec, dtype=float).reshape(3, 1))  # fmt: skip
    R, _ = cv2.Rodrigues(r)
    return make_pose(R, t.reshape(3))


def _reprojection_sq(obj: Array, img: Array, K: Array, M: Array) -> float:
    """Sum of squared reprojection errors (px^2) of ``obj`` (N, 3) seen from ``M = cMo`` against ``img`` (N, 2)."""
    cP = obj @ M[:3, :3].T + M[:3, 3]
    p = cP[:, :2] / cP[:, 2:] @ K[:2, :2].T + K[:2, 2]
    return float(((p - img) ** 2).sum())


def _in_front(obj: Array, M: Array) -> bool:
    """Whether every model point ``obj`` (N, 3) has ``Z > 0`` in the camera of ``M = cMo`` (4, 4)."""
    return bool(np.all(obj @ M[2, :3] + M[2, 3] > 0))


class KnownTargetModel:
    """``s(Upsilon)`` and ``ds/dUpsilon`` for a known target (sec. 2).

    ``Upsilon = [gtc, u theta(gRc)]``; ``kRo = gRk^T gRo``, ``kto = gRk^T (gto - gtk)``;
    ``p_jk = A [kRo kto] oP_j``; ``ds/dUpsilon = L(s, Z) M_Upsilon`` with ``L`` of Eq. (4) in pixels and
    ``M_Upsilon = diag(gRc^T, Lw^-1)``.
    """

    def __init__(self, gP: Array, K: Array) -> None:
        self.gP = np.asarray(gP, dtype=float)
        self.K = np.asarray(K, dtype=float)
        self.fx, self.fy = self.K[0, 0], self.K[1, 1]
        self.u0, self.v0 = self.K[0, 2], self.K[1, 2]

    def features(self, upsilon: Array) -> tuple[Array, Array, Array]:
        """Planned pixels (N, 2), depths ``Z`` (N,) in metres, and ``gRc``."""
        R = rotvec_to_matrix(upsilon[3:])
        cP = seq_matmul(self.gP - upsilon[:3], R)  # rows: gRc^T (gP - gtc)
        Z = cP[:, 2]
        p = np.column_stack((self.fx * cP[:, 0] / Z + self.u0, self.fy * cP[:, 1] / Z + self.v0))
        return p, Z, R

    def jacobian(self, upsilon: Array, p: Array, depth: Array, gRc: Array) -> Array:
        """``ds/dUpsilon`` (2N, 6), px per (m, rad): :func:`known_target_jacobian`."""
        return known_target_jacobian(p, depth, self.K, upsilon[3:], gRc)

    def kernel_data(self) -> tuple[int, Array, Array, float]:
        """``(KNOWN, gP, 0, 1)`` for the compiled kernel (:mod:`vsplan.planning._kernels`)."""
        return KNOWN, np.ascontiguousarray(self.gP, dtype=float), np.zeros(3), 1.0

    def depths_m(self, depth: Array) -> Array:
        """The depths ``Z`` (m), (N,): :meth:`features` gives them in metres already."""
        return np.asarray(depth, dtype=float)


def known_target_jacobian(p: Array, Z: Array, K: Array, thetau: Array, gRc: Array) -> Array:
    r"""Image Jacobian of the known-target parameterization (sec. 2), shape (2N, 6), px per (m, rad).

    .. math:: \frac{\partial \mathbf{s}}{\partial \Upsilon} = \mathbf{L}(\mathbf{s}, \mathbf{Z})
              \mathbf{M}_\Upsilon, \qquad \mathbf{M}_\Upsilon =
              \begin{bmatrix} {}^g\mathbf{R}_c^T & 0 \\ 0 & L_w^{-1} \end{bmatrix}

    with ``L`` of Eq. (4) in pixels (:func:`~vsplan.camera.interaction_matrix_pixels`) and ``M_Upsilon`` of
    sec. 2 (:func:`~vsplan.geometry.M_upsilon`, ``d* = 1``); the product is :func:`~vsplan.geometry.seq_matmul`.
    """
    return seq_matmul(interaction_matrix_pixels(p, Z, K), M_upsilon(thetau, gRc, 1.0))


def _view_poses(oP: Array, si: Array, sg: Array, K: Array, iMo: ArrayLike | None,
                gMo: ArrayLike | None) -> dict[str, Array]:  # fmt: skip
    """``{"iMo", "gMo"}``: the given target poses (checked rigid) or their estimates from the initial and desired
    images (:func:`estimate_pose`); every model point must be in front of both cameras
    (:class:`PointBehindCameraError`)."""
    poses = {}
    for name, given, s in (("iMo", iMo, si), ("gMo", gMo, sg)):
        M = estimate_pose(oP, s, K, name) if given is None else check_rigid(given, name)
        Z = (oP @ M[:3, :3].T + M[:3, 3])[:, 2]
        if np.any(Z <= 0):
            cam = "initial" if name == "iMo" else "desired"
            raise PointBehindCameraError(
                f"{name}: target point {int(np.argmin(Z))} is behind the {cam} camera (Z = {Z.min():.3f} m)"
            )
        poses[name] = M
    return poses


def _initial_upsilon(poses: dict[str, Array]) -> tuple[Array, Array]:
    """``(Upsilon_0, gMo)`` from the two target poses (sec. 2): ``gRi = gRo iRo^T``, ``gti = -gRi ito + gto``."""
    gMi = poses["gMo"] @ inv_pose(poses["iMo"])
    return np.concatenate((gMi[:3, 3], matrix_to_rotvec(gMi[:3, :3]))), poses["gMo"]


def plan_known_target(
    model_points: ArrayLike,
    s_init: ArrayLike,
    s_goal: ArrayLike,
    K: ArrayLike,
    image_size: tuple[int, int],
    *,
    iMo: ArrayLike | None = None,
    gMo: ArrayLike | None = None,
    implementation: Implementation = "fast",
    occluders: list | None = None,
    occlusion_margin_px: float | None = None,
    occlusion_gain: float = 1.0,
    occlusion_clearance_px: float | None = None,
    joints: JointLimitSettings | None = None,
    strategy: Strategy = "auto",
    search: SearchOptions | None = None,
    rng: np.random.Generator | None = None,
    **options,
) -> PlanResult:
    """Plan image trajectories for a known target (sec. 2).

    Parameters
    ----------
    model_points : array_like, shape (N, 3)
        ``oP_j``, the target model in metres (object frame).
    s_init, s_goal : array_like, shape (N, 2)
        Measured initial and desired image points (px), same order as the model.
    K : array_like, shape (3, 3)
        Intrinsics ``A`` (the estimate the planner works with).
    image_size : (int, int)
        ``(width, height)`` in pixels.
    iMo, gMo : array_like, shape (4, 4), optional
        Target poses in the initial and goal camera frames (checked); default :func:`estimate_pose` of the views.
    implementation : {"fast", "reference"}
        Eq. (1) in the compiled kernel (:mod:`vsplan.planning.fast`, default) or the readable
        :func:`~vsplan.planning.core.generate_path`: the same path (to rounding).
    occluders : list of array_like, each (V, 3), optional
        Convex occluders' vertices in the **target frame** (m) (the goal frame's follow from ``gMo``): the
        occlusion potential (:mod:`vsplan.planning.occlusion`, in both implementations).
    occlusion_margin_px, occlusion_gain, occlusion_clearance_px : float or None
        ``m`` (px), ``b_o``, ``c`` (px) of the occlusion potential (None: :mod:`~vsplan.planning.occlusion`'s defaults).
    joints : JointLimitSettings, optional
        The robot (T-RA 2002): joints tracked along the plan; with ``joints.gain > 0`` the joint-limit force is
        added to Eq. (1) (a plan that cannot keep them inside their limits ends ``JOINT_LIMIT``).
    strategy, search, rng
        Which planner makes the plan (:mod:`vsplan.planning.strategy`: ``"field"``, ``"global"`` or, default,
        ``"auto"``: the field, then the global search if it stalls; no path within the budget:
        ``NO_PATH_FOUND``), the search's :class:`~vsplan.planning.global_search.SearchOptions` and its
        ``numpy.random.Generator`` (default: seeded from the scene).
    **options
        Fields of :class:`~vsplan.planning.core.PlannerOptions` (``alpha`` px, ``repulsion``, ``step_px``, ...).

    Returns
    -------
    PlanResult
        ``method="known_target"``, with ``depths`` ``Z*_k`` for the servo.

    Raises
    ------
    InvalidInputError
        Bad shapes, fewer than 4 points, NaN/inf, invalid ``K``, collinear points (and its subclasses).
    """
    opts = PlannerOptions(**options)  # alpha resolved for the image width by plan_path and build_result
    check_implementation(implementation)
    check_strategy(strategy)
    si, sg, K, size = validate_views(s_init, s_goal, K, image_size)
    oP = as_points(model_points, "model_points", 3)
    if oP.shape[0] != si.shape[0]:
        raise InvalidInputError(f"model_points has {oP.shape[0]} points but s_init has {si.shape[0]}")
    ups0, gMo = _initial_upsilon(_view_poses(oP, si, sg, K, iMo, gMo))
    model = KnownTargetModel(oP @ gMo[:3, :3].T + gMo[:3, 3], K)
    arm = None if joints is None else joints.model(ups0, 1.0)
    gX = [np.asarray(X, dtype=float) @ gMo[:3, :3].T + gMo[:3, 3] for X in occluders or ()]
    occlusion = occlusion_potential(gX, K, size[0], occlusion_margin_px, occlusion_gain,
                                    occlusion_clearance_px) if gX else None  # fmt: skip
    path = plan_path(model, ups0, K, size, opts, implementation, occlusion=occlusion, joints=arm, strategy=strategy,
                     search=search, rng=rng)  # fmt: skip
    gMk = stack_poses(path["gRc"], path["upsilon"][:, :3])
    return build_result("known_target", path, si, sg, K, size, opts, gMk=gMk, depths=path["depth"], d_star=None)
