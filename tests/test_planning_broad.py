"""The library defaults of both planners converge in view on broad random scenes (issue 10).

Scenes: a square target of side 50-300 mm, tilted 0-85 deg about a random in-plane axis, any in-plane
rotation, centre offset 0-100 mm from the goal camera's axis, 0.12-0.8 m in front of it; the initial camera at
the paper's displacement ``gMi = [exp(u theta) | -t]``, t = (300, 550, 120) mm, u theta = (28, 78, 147) deg.
A scene is kept only if both views are valid: every mark >= 20 px inside both 640x480 images (f = 800 px)
and both cameras on the marks' side of the target plane (``z_o < 0``, the rendered marks' visible side).
The distribution is the issue's, not tuned. ``plan_known_target`` / ``plan_planar_target`` run with their
defaults (exact intrinsics and d*). A plan counts as a success if it ends ``converged`` with every planned
point strictly inside the image at every step.

Measured on 200 scenes of seed 2026: known 200/200, planar 200/200 converged in view.
"""

import numpy as np

from vsplan.camera import Intrinsics, image_margin
from vsplan.cases import (
    PAPER_THETAU_DEG,
    PAPER_TRANSLATION_M,
    initial_pose_from_displacement,
    make_case,
    square_target,
)
from vsplan.geometry import inv_pose, make_pose, rotvec_to_matrix
from vsplan.planning import plan_known_target, plan_planar_target

INTR = Intrinsics(800.0, 800.0, 320.0, 240.0, 640, 480)
GMI = initial_pose_from_displacement(PAPER_TRANSLATION_M, PAPER_THETAU_DEG)
N_SCENES = 200


def both_views_valid(case) -> bool:
    """Every mark in front of and >= 20 px inside both images; both cameras on the marks' side of the plane."""
    for cMo, s in ((case.gMo, case.s_goal), (inv_pose(case.gMi) @ case.gMo, case.s_init)):
        Z = (case.model_points @ cMo[:3, :3].T + cMo[:3, 3])[:, 2]
        if np.any(Z <= 0) or inv_pose(cMo)[2, 3] >= 0:  # camera centre in the object frame: z_o < 0
            return False
        if image_margin(s, INTR.image_size).min() < 20.0:
            return False
    return True


def broad_scene(rng):
    """One accepted scene (redrawn until both views are valid) and its parameters."""
    while True:
        side = rng.uniform(0.05, 0.30)
        tilt = np.deg2rad(rng.uniform(0.0, 85.0))
        tilt_axis = rng.uniform(0.0, 2 * np.pi)
        yaw = rng.uniform(0.0, 2 * np.pi)
        offset, offset_angle = rng.uniform(0.0, 0.1), rng.uniform(0.0, 2 * np.pi)
        distance = rng.uniform(0.12, 0.8)
        gRo = rotvec_to_matrix(tilt * np.array([np.cos(tilt_axis), np.sin(tilt_axis), 0.0])) @ rotvec_to_matrix(
            [0.0, 0.0, yaw]
        )
        gMo = make_pose(gRo, [offset * np.cos(offset_angle), offset * np.sin(offset_angle), distance])
        case = make_case(INTR, square_target(side), gMo, GMI)
        if both_views_valid(case):
            return case, {"side_mm": 1e3 * side, "tilt_deg": np.rad2deg(tilt), "distance_m": distance}


def test_library_defaults_converge_in_view_on_broad_scenes():
    rng = np.random.default_rng(2026)
    K, size = INTR.K, INTR.image_size
    ok = {"known": 0, "planar": 0}
    failures = []
    steps = {"known": [], "planar": []}
    for i in range(N_SCENES):
        case, info = broad_scene(rng)
        for kind in ("known", "planar"):
            try:
                if kind == "known":
                    r = plan_known_target(case.model_points, case.s_init, case.s_goal, K, size)
                else:
                    r = plan_planar_target(case.s_init, case.s_goal, K, size, case.d_star)
            except Exception as exc:  # a named planner error is a failure of this scene, reported below
                failures.append((i, kind, type(exc).__name__, str(exc), info))
                continue
            if r.converged and r.margin_px.min() > 0:
                ok[kind] += 1
                steps[kind].append(r.steps)
            else:
                failures.append((i, kind, str(r.status), r.message, info))
    for f in failures:
        print("failure:", f)
    print(
        f"converged in view: known {ok['known']}/{N_SCENES}, planar {ok['planar']}/{N_SCENES}; median steps "
        f"known {np.median(steps['known']):.0f}, planar {np.median(steps['planar']):.0f}"
    )
    assert ok["known"] >= 0.99 * N_SCENES
    assert ok["planar"] >= 0.99 * N_SCENES
