"""The planner's output: the planned path in Upsilon and the planned image trajectories s*_k."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from vsplan._types import Array


class PlanStatus(StrEnum):
    """How a planning run ended. Only ``CONVERGED`` means the path reaches the goal."""

    CONVERGED = "converged"
    #: No progress towards the goal over a window of steps (attractive and repulsive forces balance), or a
    #: zero total force. The goal itself is never a point of the barrier (``potentials.influence_distances``).
    LOCAL_MINIMUM = "local_minimum"
    #: The iteration cap was reached before the goal.
    ITERATION_CAP = "iteration_cap"
    #: The step policy could not find a step that keeps every point inside the image.
    STEP_COLLAPSE = "step_collapse"
    #: A planned point went behind the camera (only possible without the barrier).
    DEGENERATE = "degenerate_geometry"
    #: No step, or no progress, keeps every mark out of an occluder's silhouette (vsplan.planning.occlusion).
    OCCLUDED = "occluded"
    #: No step keeps both every point inside the image and every joint inside its limits (T-RA 2002 sequel,
    #: :mod:`vsplan.planning.joint_limits`).
    JOINT_LIMIT = "joint_limit"
    #: The field failed (or was not asked) and the global planner (:mod:`vsplan.planning.global_search`) found
    #: no path within its budget.
    NO_PATH_FOUND = "no_path_found"


#: Failure classes (:func:`failure_class`), one name per way a plan can fail.
FAILURE_CLASSES: tuple[str, ...] = (
    "no_progress",  # LOCAL_MINIMUM: stalled short of the goal
    "iteration_cap",  # ITERATION_CAP: the derived budget ran out
    "step_collapse",  # STEP_COLLAPSE: no border-safe step
    "degenerate_path",  # DEGENERATE: a planned point went behind the camera (no barrier)
    "occluded",  # OCCLUDED: no step / no progress keeps the marks off an occluder
    "joint_limit",  # JOINT_LIMIT: no step keeps the joints inside their limits
    "no_path_found",  # NO_PATH_FOUND: the global planner found no path within its budget
    "occluded_view",  # OccludedGoalError: a desired or initial mark inside an occluder's silhouette
    "behind_plane",  # CameraBehindPlaneError: initial camera behind the target plane (det H <= 0)
    "point_behind_camera",  # PointBehindCameraError: a mark behind a camera, or no visible decomposition
    "point_outside_image",  # PointOutsideImageError: an initial or desired mark outside its image
    "degenerate_target",  # DegenerateGeometryError: collinear marks, no pose / homography
    "invalid_input",  # any other InvalidInputError (shapes, NaN, K, d*)
    "error",  # anything else (a bug)
)

_STATUS_CLASS = {
    "local_minimum": "no_progress",
    "iteration_cap": "iteration_cap",
    "step_collapse": "step_collapse",
    "degenerate_geometry": "degenerate_path",
    "occluded": "occluded",
    "joint_limit": "joint_limit",
    "no_path_found": "no_path_found",
}


def failure_class(outcome: PlanResult | BaseException) -> str | None:
    """Name of the failure class of a plan or of the exception a planner raised; ``None`` if converged.

    Every planning failure maps to one of :data:`FAILURE_CLASSES`, so a sweep can count failures by class:
    a :class:`PlanResult` by its status, an exception by its type (most specific first).
    """
    if isinstance(outcome, PlanResult):
        return None if outcome.converged else _STATUS_CLASS[str(outcome.status)]
    from vsplan.errors import (
        CameraBehindPlaneError,
        DegenerateGeometryError,
        InvalidInputError,
        PointBehindCameraError,
        PointOutsideImageError,
    )
    from vsplan.planning.occlusion import OccludedGoalError

    for cls, name in (
        (OccludedGoalError, "occluded_view"),
        (CameraBehindPlaneError, "behind_plane"),
        (PointBehindCameraError, "point_behind_camera"),
        (PointOutsideImageError, "point_outside_image"),
        (DegenerateGeometryError, "degenerate_target"),
        (InvalidInputError, "invalid_input"),
    ):
        if isinstance(outcome, cls):
            return name
    return "error"


@dataclass
class PlanResult:
    """A planned path, one entry per path step ``k = 0 .. steps-1``.

    Attributes
    ----------
    method : str
        ``"known_target"`` (sec. 2) or ``"planar_target"`` (sec. 3).
    status : PlanStatus
    upsilon : ndarray, shape (steps, 6)
        ``Upsilon_k``: ``[gtc (m), u theta (rad)]`` (known) or ``[gtc / d* (unitless), u theta]`` (planar).
    features : ndarray, shape (steps, N, 2)
        Planned image points ``s*_k`` in pixels; ``features[0]`` is the measured initial image, ``features[-1]``
        the desired image when converged.
    depths : ndarray, shape (steps, N) or None
        ``Z*_k`` (m) of every point, known target only (for the servo's ``L(s*_k, Z*_k)``).
    rho : ndarray, shape (steps, N) or None
        ``rho_jk = Z_jk / d*`` (Eq. 8), planar target only (``L(s*_k, d*-hat)`` uses ``Z = rho * d*-hat``).
    force_attractive, force_repulsive : ndarray, shape (steps, 6)
        ``F_a`` (Eq. 2) and ``F_r`` at each step (Upsilon units).
    margin_px : ndarray, shape (steps,)
        Smallest distance of a planned point to the image border (px); negative if a point is outside.
    step_length : ndarray, shape (steps,)
        ``epsilon_k`` of Eq. (1) (Upsilon units) actually used to reach step k (0 for k = 0); the step policy
        makes the fastest point move ``options["step_px"]`` px per step.
    K : ndarray, shape (3, 3)
        Intrinsics the planner used (the estimate, which may be wrong).
    image_size : tuple of int
        ``(width, height)``.
    gMk : ndarray, shape (steps, 4, 4)
        Planned camera poses in the goal frame (planar: translation in units of d*, times ``d_star``).
    d_star : float or None
        The ``d*`` the planner was given (planar); only scales ``gMk``.
    n_star : ndarray, shape (3,) or None
        Plane normal in the goal frame (planar).
    endpoint_residual_px : tuple of float
        Max distance (px) between the model's prediction and the measured initial / desired points; the
        residual is blended out along the path so the trajectory starts and ends on the measurements.
    message : str
        Human-readable detail on the status.
    joint_positions : ndarray, shape (steps, n) or None
        The robot's joints along the plan (rad or m) when the planner knew the robot
        (:class:`~vsplan.planning.joint_limits.JointLimitSettings`).
    joint_margin : ndarray, shape (steps,) or None
        Smallest distance of a joint to its limit at each step (rad or m).
    force_joint_limit : ndarray, shape (steps, 6) or None
        The joint-limit force ``F_q`` (T-RA 2002) at each step (Upsilon units).
    """

    method: str
    status: PlanStatus
    upsilon: Array
    features: Array
    force_attractive: Array
    force_repulsive: Array
    margin_px: Array
    step_length: Array
    K: Array
    image_size: tuple[int, int]
    gMk: Array
    depths: Array | None = None
    rho: Array | None = None
    d_star: float | None = None
    n_star: Array | None = None
    endpoint_residual_px: tuple[float, float] = (0.0, 0.0)
    message: str = ""
    options: dict = field(default_factory=dict)
    joint_positions: Array | None = None
    joint_margin: Array | None = None
    force_joint_limit: Array | None = None

    @property
    def min_joint_limit_margin(self) -> float | None:
        """Smallest distance of any joint to its limit along the plan (rad or m), or None without a robot."""
        return None if self.joint_margin is None else float(np.min(self.joint_margin))

    @property
    def converged(self) -> bool:
        """True only if the path reached the goal (``status == CONVERGED``)."""
        return self.status == PlanStatus.CONVERGED

    @property
    def failure_class(self) -> str | None:
        """:func:`failure_class` of this plan (``None`` if converged)."""
        return failure_class(self)

    @property
    def steps(self) -> int:
        """Number of path samples (including the start)."""
        return int(self.features.shape[0])

    @property
    def path_parameter(self) -> Array:
        """Normalized arc length of the path in Upsilon, shape (steps,), from 0 to 1."""
        d = np.linalg.norm(np.diff(self.upsilon, axis=0), axis=1)
        c = np.concatenate(([0.0], np.cumsum(d)))
        return c / c[-1] if c[-1] > 0 else c

    def reference_depths(self, d_star_hat: float | None = None) -> Array:
        """Depths for the servo's ``L-hat`` at every step, shape (steps, N), metres.

        Known target: ``Z*_k``. Planar target: ``rho_k * d_star_hat`` (sec. 4, ``L(s*_k, d*-hat)``).
        """
        if self.depths is not None:
            return self.depths
        if self.rho is None or d_star_hat is None:
            raise ValueError("planar plan: reference_depths needs d_star_hat")
        return self.rho * float(d_star_hat)
