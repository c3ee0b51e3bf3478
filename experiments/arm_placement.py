"""Where to put an arm's base for the paper's scene: a grid search scored by the minimum joint margin.

For each base position (relative to the target, on the table, not rotated) the script solves the IK of the
goal and the initial camera poses (hand-eye of ``configs/robots``), then follows the straight interpolation of
the camera pose between them (``t`` linear, ``u theta`` of the relative rotation linear, 60 samples) by
differential IK from the initial configuration, and scores the base by the smallest distance of any joint to
its limit along the way (rad). It prints the best bases; ``vsplan.sim.robots.ARMS[...].base_offset`` holds
the one chosen. No simulator is involved (:class:`vsplan.kinematics.KinematicChain`). About 1-3 min per arm::

    .venv/bin/python experiments/arm_placement.py --robot xarm6 [--json]
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from vsplan.errors import UnreachablePoseError
from vsplan.geometry import inv_pose, make_pose, matrix_to_rotvec, rotvec_to_matrix
from vsplan.kinematics import KinematicChain
from vsplan.robot_models import ARM_HAND_EYE, ARMS, resolve_urdf
from vsplan.sim.scene import ARM_JOINT_MARGIN, paper_camera_poses


def hand_eye() -> np.ndarray:
    """``eMc`` of the robot configs (:data:`vsplan.robot_models.ARM_HAND_EYE`)."""
    return ARM_HAND_EYE.copy()


def path_margin(
    chain: KinematicChain, home: np.ndarray, wMe_goal: np.ndarray, wMe_init: np.ndarray, n: int = 60
) -> tuple[float, np.ndarray, np.ndarray]:
    """Minimum joint margin (rad) along the interpolated path; the goal and initial configurations."""
    q_goal = chain.ik(wMe_goal, q0=home, margin=ARM_JOINT_MARGIN, n_random_starts=4)
    q_init = chain.ik(wMe_init, q0=q_goal, margin=ARM_JOINT_MARGIN, n_random_starts=4)
    D = inv_pose(wMe_init) @ wMe_goal
    w = matrix_to_rotvec(D[:3, :3])
    q = q_init
    worst = min(chain.margins(q_goal).min(), chain.margins(q_init).min())
    for s in np.linspace(0.0, 1.0, n)[1:]:
        M = wMe_init @ make_pose(rotvec_to_matrix(s * w), s * D[:3, 3])
        q = chain.ik(M, q0=q, margin=0.0, n_random_starts=0)
        worst = min(worst, float(chain.margins(q).min()))
    return float(worst), q_goal, q_init


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", choices=sorted(ARMS), default="xarm6")
    ap.add_argument("--step", type=float, default=0.1, help="grid step (m)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    spec = ARMS[args.robot]
    eMc_inv = inv_pose(hand_eye())
    _, wMc_goal, wMc_init = paper_camera_poses()
    home = np.asarray(spec.home)
    rows = []
    for x in np.arange(-0.7, 0.5 + 1e-9, args.step):
        for y in np.arange(-0.3, 1.1 + 1e-9, args.step):
            chain = KinematicChain.from_urdf(
                resolve_urdf(spec.urdf), spec.flange_link, base_pose=make_pose(np.eye(3), [x, y, 0.0]), name=spec.name
            )
            try:
                m, qg, qi = path_margin(chain, home, wMc_goal @ eMc_inv, wMc_init @ eMc_inv)
            except UnreachablePoseError:
                continue
            rows.append(
                {
                    "x": round(float(x), 3),
                    "y": round(float(y), 3),
                    "min_margin_rad": round(m, 4),
                    "q_goal": np.round(qg, 3).tolist(),
                    "q_init": np.round(qi, 3).tolist(),
                }
            )
    rows.sort(key=lambda r: -r["min_margin_rad"])
    if args.json:
        print(json.dumps({"robot": args.robot, "reachable_bases": len(rows), "best": rows[:5]}))
    else:
        print(f"{args.robot}: {len(rows)} reachable bases; best (x, y) m and min joint margin along the path (rad):")
        for r in rows[:10]:
            print(f"  ({r['x']:+.2f}, {r['y']:+.2f})  {r['min_margin_rad']:.3f}   q_goal={r['q_goal']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
