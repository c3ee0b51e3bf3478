"""Bad input to the planners raises a specific error saying what is wrong."""

import numpy as np
import pytest

from vsplan.cases import paper_case
from vsplan.errors import DegenerateGeometryError, InvalidInputError, PointBehindCameraError, PointOutsideImageError
from vsplan.geometry import make_pose
from vsplan.planning import plan_known_target, plan_planar_target

CASE = paper_case()
K = CASE.intrinsics.K
SIZE = CASE.intrinsics.image_size
OP, SI, SG = CASE.model_points, CASE.s_init, CASE.s_goal


def both(si=SI, sg=SG, k=K, size=SIZE, op=OP, **kw):
    """Call both planners; each must raise."""
    return [
        lambda: plan_known_target(op, si, sg, k, size, **kw),
        lambda: plan_planar_target(si, sg, k, size, 0.4, **kw),
    ]


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"si": SI[:3], "sg": SG[:3], "op": OP[:3]}, InvalidInputError, "at least 4"),
        ({"si": SI[:, :1]}, InvalidInputError, r"shape \(N, 2\)"),
        ({"sg": SG[:3]}, InvalidInputError, "at least 4|same shape"),
        ({"si": np.where(np.arange(8).reshape(4, 2) == 3, np.nan, SI)}, InvalidInputError, "NaN"),
        ({"sg": np.where(np.arange(8).reshape(4, 2) == 0, np.inf, SG)}, InvalidInputError, "NaN or inf"),
        ({"k": np.diag([0.0, 800.0, 1.0])}, InvalidInputError, "focal"),
        ({"k": np.array([[-800.0, 0, 320], [0, 800, 240], [0, 0, 1]])}, InvalidInputError, "focal"),
        ({"si": SI + [[400.0, 0]] * 4}, PointOutsideImageError, "s_init: point"),
        ({"sg": SG - [[0, 200.0]] * 4}, PointOutsideImageError, "s_goal: point"),
        ({"si": np.array([[100.0, 100], [200, 200], [300, 300], [400, 400]])}, DegenerateGeometryError, "collinear"),
        ({"size": (0, 480)}, InvalidInputError, "image_size"),
    ],
)
def test_bad_views(kwargs, exc, match):
    for call in both(**kwargs):
        with pytest.raises(exc, match=match):
            call()


def test_known_target_specific_errors():
    with pytest.raises(InvalidInputError, match="model_points has 5 points"):
        plan_known_target(np.vstack((OP, [[0, 0, 0.0]])), SI, SG, K, SIZE)
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        line = np.column_stack((np.linspace(0, 0.1, 4), np.zeros(4), np.zeros(4)))
        plan_known_target(line, SI, SG, K, SIZE)
    behind = make_pose(np.eye(3), [0, 0, -0.4])
    with pytest.raises(PointBehindCameraError, match="behind the desired camera"):
        plan_known_target(OP, SI, SG, K, SIZE, gMo=behind)
    with pytest.raises(PointBehindCameraError, match="behind the initial camera"):
        plan_known_target(OP, SI, SG, K, SIZE, iMo=behind)


def test_bad_d_star_and_options():
    with pytest.raises(InvalidInputError, match="d_star"):
        plan_planar_target(SI, SG, K, SIZE, -1.0)
    with pytest.raises(ValueError, match="alpha"):
        plan_planar_target(SI, SG, K, SIZE, 0.4, alpha=0.0)
    with pytest.raises(TypeError):
        plan_planar_target(SI, SG, K, SIZE, 0.4, not_an_option=3)
