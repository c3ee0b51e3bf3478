"""The paper's experimental case (sec. 5) as numbers, shared by tests, simulation and configs.

See ``docs/paper_case.md``. This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vsplan._types import Array
from vsplan.camera import Intrinsics, project_points
from vsplan.geometry import inv_pose, make_pose, rotvec_to_matrix, transform_points

#: The paper's displacement between the initial and desired camera (sec. 5).
PAPER_TRANSLATION_M = (0.300, 0.550, 0.120)
PAPER_THETAU_DEG = (28.0, 78.0, 147.0)


def square_target(side: float) -> Array:
    """Four coplanar marks at the corners of a square of side ``side`` (m), object frame, shape (4, 3)."""
    h = 0.5 * side
    return np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])


def initial_pose_from_displacement(translation_m, thetau_deg) -> Array:
    """``gMi = [exp([u theta]_x) | -t]``, the reading of the paper's displacement that keeps the target in view."""
    return make_pose(rotvec_to_matrix(np.deg2rad(np.asarray(thetau_deg, dtype=float))), -np.asarray(translation_m))


@dataclass(frozen=True)
class PlanningCase:
    """A planning problem with its ground truth.

    Attributes
    ----------
    intrinsics : Intrinsics
    model_points : ndarray, shape (N, 3)
        ``oP`` (m).
    gMo : ndarray, shape (4, 4)
        Target in the goal camera frame.
    gMi : ndarray, shape (4, 4)
        Initial camera in the goal camera frame.
    s_init, s_goal : ndarray, shape (N, 2)
        Exact projections (px) in the initial and desired images.
    """

    intrinsics: Intrinsics
    model_points: Array
    gMo: Array
    gMi: Array
    s_init: Array
    s_goal: Array

    @property
    def d_star(self) -> float:
        """Distance of the target plane to the goal camera (m)."""
        n = self.gMo[:3, 2]
        return float(abs(n @ self.gMo[:3, 3]))


def make_case(
    intrinsics: Intrinsics,
    model_points: Array,
    gMo: Array,
    gMi: Array,
) -> PlanningCase:
    """Project the model into both cameras and bundle a :class:`PlanningCase`."""
    K = intrinsics.K
    s_goal = project_points(transform_points(gMo, model_points), K)[0]
    s_init = project_points(transform_points(inv_pose(gMi) @ gMo, model_points), K)[0]
    return PlanningCase(intrinsics, np.asarray(model_points, float), gMo, gMi, s_init, s_goal)


def paper_case(
    width: int = 640,
    height: int = 480,
    f: float = 800.0,
    side: float = 0.15,
    distance: float = 0.4,
    translation_m=PAPER_TRANSLATION_M,
    thetau_deg=PAPER_THETAU_DEG,
) -> PlanningCase:
    """The paper's case: square target fronto-parallel ``distance`` m in front of the goal camera.

    Focal length ``f`` is given for a 640-pixel-wide image and scaled with ``width`` so that smaller images
    see the same scene.
    """
    scale = width / 640.0
    intr = Intrinsics(f * scale, f * scale, width / 2.0, height / 2.0, width, height)
    gMo = make_pose(np.eye(3), [0.0, 0.0, distance])
    return make_case(intr, square_target(side), gMo, initial_pose_from_displacement(translation_m, thetau_deg))
