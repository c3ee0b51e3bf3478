"""Every planning failure has a class (``vsplan.planning.failure_class``); the planar planner names the camera
behind the target plane (det H <= 0, which ``cv2.decomposeHomographyMat`` does not handle)."""

import numpy as np
import pytest

from vsplan.cases import make_case, paper_case
from vsplan.errors import (
    CameraBehindPlaneError,
    DegenerateGeometryError,
    InvalidInputError,
    PointBehindCameraError,
    PointOutsideImageError,
)
from vsplan.geometry import make_pose, rotvec_to_matrix
from vsplan.homography import planar_motion_from_images
from vsplan.planning import FAILURE_CLASSES, PlanStatus, failure_class, plan_known_target, plan_planar_target

CASE = paper_case()
K = CASE.intrinsics.K
SIZE = CASE.intrinsics.image_size


def behind_plane_case():
    """Marks on the plane z = 0.4 m (goal frame); the initial camera beyond it (z = 0.7 m), looking back.

    The marks' images are valid in both views (a two-sided target would be seen), but the initial camera is
    on the other side of the plane: det H < 0.
    """
    gMi = make_pose(rotvec_to_matrix([0.0, np.pi, 0.0]) @ rotvec_to_matrix([0.0, 0.0, 0.3]), [0.02, -0.01, 0.75])
    return make_case(CASE.intrinsics, CASE.model_points, CASE.gMo, gMi)


def test_det_h_is_negative_behind_the_plane_and_the_planar_planner_names_it():
    case = behind_plane_case()
    assert np.all((case.s_init > 0) & (case.s_init < SIZE)), "the marks are in the initial image"
    with pytest.raises(CameraBehindPlaneError, match="initial camera behind the target plane"):
        planar_motion_from_images(case.s_goal, case.s_init, K)
    with pytest.raises(CameraBehindPlaneError) as info:
        plan_planar_target(case.s_init, case.s_goal, K, SIZE, 0.4)
    assert failure_class(info.value) == "behind_plane"
    assert isinstance(info.value, DegenerateGeometryError) and isinstance(info.value, InvalidInputError)


def test_det_h_is_positive_on_the_goal_side():
    """The paper case (camera on the goal camera's side): no error, and the plan converges."""
    motion, _, H = planar_motion_from_images(CASE.s_goal, CASE.s_init, K)
    # det H = 1 - n*^T gtc / d* (Eq. 7): positive on the goal camera's side.
    assert np.linalg.det(H) == pytest.approx(1.0 - motion.n_star @ motion.gtc_over_d, rel=1e-9)
    assert np.linalg.det(H) > 0
    assert plan_planar_target(CASE.s_init, CASE.s_goal, K, SIZE, CASE.d_star).failure_class is None


@pytest.mark.parametrize(
    ("status", "name"),
    [
        (PlanStatus.LOCAL_MINIMUM, "no_progress"),
        (PlanStatus.ITERATION_CAP, "iteration_cap"),
        (PlanStatus.STEP_COLLAPSE, "step_collapse"),
        (PlanStatus.DEGENERATE, "degenerate_path"),
    ],
)
def test_every_failed_status_has_a_class(status, name):
    opts = {
        PlanStatus.LOCAL_MINIMUM: {"alpha": 200.0, "stall_window": 10, "stall_fraction": 0.99},
        PlanStatus.ITERATION_CAP: {"max_iterations": 50},
        PlanStatus.STEP_COLLAPSE: {"alpha": 20.0, "step_px": 8.0, "min_step_px": 8.0},
        PlanStatus.DEGENERATE: {"repulsion": False},
    }[status]
    case = CASE
    if status == PlanStatus.DEGENERATE:  # the straight line in Upsilon takes a point behind the camera
        case = make_case(
            CASE.intrinsics,
            CASE.model_points,
            CASE.gMo,
            make_pose(rotvec_to_matrix([0, np.deg2rad(170), 0]), [0, 0, 0.8]),
        )
    # the field's own outcomes (strategy "auto" would run the global planner after a local minimum)
    r = plan_known_target(case.model_points, case.s_init, case.s_goal, K, SIZE, strategy="field", **opts)
    assert r.status == status, r.message
    assert r.failure_class == failure_class(r) == name
    assert name in FAILURE_CLASSES


def test_exceptions_map_to_classes():
    collinear = np.array([[100.0, 100.0], [200.0, 200.0], [300.0, 300.0], [400.0, 400.0]])
    outside = CASE.s_goal.copy()
    outside[0] = [-5.0, 100.0]
    cases = [
        (lambda: plan_planar_target(collinear, CASE.s_goal, K, SIZE, 0.4), "degenerate_target"),
        (lambda: plan_planar_target(CASE.s_init, outside, K, SIZE, 0.4), "point_outside_image"),
        (lambda: plan_planar_target(CASE.s_init, CASE.s_goal, K, SIZE, -1.0), "invalid_input"),
        (lambda: plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE,
                                   gMo=make_pose(np.eye(3), [0, 0, -0.4])), "point_behind_camera"),
    ]  # fmt: skip
    for fn, name in cases:
        with pytest.raises(InvalidInputError) as info:
            fn()
        assert failure_class(info.value) == name, (name, info.value)
    assert isinstance(PointBehindCameraError("x"), InvalidInputError)
    assert isinstance(PointOutsideImageError("x"), InvalidInputError)
    assert failure_class(RuntimeError("bug")) == "error"
