"""Speed of the planner with the joint-limit potential (T-RA 2002) on the paper case, xArm6 and Panda.

The paper's displacement and target (known target, sec. 2, exact projections at 640x480, alpha = 50 px), the
arm cases' hand-eye transform and base placements (``vsplan.robot_models.ARMS``; the xArm6 also at the base of
``configs/robots/xarm6_joint_limits.toml``, where the potential acts), initial and goal joints from IK with a
0.15 rad margin. For each case it times warm whole plans (``plan_known_target`` with
``joints=JointLimitSettings(...)``, compiled kernel): the paper's plan without the robot, the plan tracking the
joints with the potential off (gain 0) and on (gain 1). It prints a table (``--json``: one JSON object) and never
asserts on timings::

    .venv/bin/python experiments/benchmarks/plan_joint_limits.py [--repeats 20] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from vsplan.camera import project_points
from vsplan.geometry import inv_pose, make_pose, transform_points
from vsplan.planning import plan_known_target
from vsplan.planning.joint_limits import JointLimitSettings
from vsplan.robot_models import ARM_HAND_EYE, ARMS, chain_for
from vsplan.sim.scene import ARM_JOINT_MARGIN, paper_camera_poses
from vsplan.sim.target import square_marks

K = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
CASES = {
    "xarm6 (ARMS base)": ("xarm6", None),
    "xarm6 (xarm6_joint_limits base)": ("xarm6", (-0.5, 0.1, 0.15)),
    "panda (ARMS base)": ("panda", None),
}


def median_ms(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls (after one warm-up call), ms."""
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    wMo, wMg, wMi = paper_camera_poses()
    oP = square_marks(0.15)
    s_i = project_points(transform_points(inv_pose(wMi) @ wMo, oP), K)[0]
    s_g = project_points(transform_points(inv_pose(wMg) @ wMo, oP), K)[0]
    cMe = inv_pose(ARM_HAND_EYE)
    out: dict[str, dict] = {}
    base_ms = median_ms(lambda: plan_known_target(oP, s_i, s_g, K, SIZE, alpha=50), args.repeats)
    for label, (robot, base) in CASES.items():
        b = np.asarray(ARMS[robot].base_offset if base is None else base)
        chain = chain_for(robot, make_pose(np.eye(3), b))
        q_goal = chain.ik(wMg @ cMe, q0=np.asarray(ARMS[robot].home), margin=ARM_JOINT_MARGIN)
        q_init = chain.ik_continuation(wMi @ cMe, q_goal, margin=ARM_JOINT_MARGIN)  # as the scene does
        row: dict = {"plan_without_robot_ms": base_ms}
        for gain in (0.0, 1.0):
            js = JointLimitSettings(chain, ARM_HAND_EYE, q_init, gain=gain)
            plan = plan_known_target(oP, s_i, s_g, K, SIZE, alpha=50, joints=js)
            key = "potential_on" if gain else "potential_off"
            row[f"{key}_ms"] = median_ms(lambda js=js: plan_known_target(oP, s_i, s_g, K, SIZE, alpha=50, joints=js),
                                         args.repeats)  # fmt: skip
            row[f"{key}_status"] = str(plan.status)
            row[f"{key}_steps"] = plan.steps
            row[f"{key}_min_joint_margin_rad"] = plan.min_joint_limit_margin
        out[label] = row
    if args.json:
        print(json.dumps(out))
        return
    print(f"paper case, known target, 640x480, median of {args.repeats} warm plans (compiled kernel)")
    print(f"{'case':34s} {'no robot':>9s} {'gain 0':>9s} {'gain 1':>9s}  status (gain 0 / 1), min joint margin")
    for label, r in out.items():
        print(f"{label:34s} {r['plan_without_robot_ms']:8.1f}ms {r['potential_off_ms']:8.1f}ms "
              f"{r['potential_on_ms']:8.1f}ms  {r['potential_off_status']} "
              f"{r['potential_off_min_joint_margin_rad']:.3f} / {r['potential_on_status']} "
              f"{r['potential_on_min_joint_margin_rad']:.3f} rad")  # fmt: skip


if __name__ == "__main__":
    main()
