"""Cost of the occlusion potential (vsplan.planning.occlusion): the paper case with fig5_occluder's plate.

Prints, for the known-target planner (sec. 2) and the planar one (sec. 3), the field alone (``strategy="field"``):

* the plan without occluders, compiled (``implementation="fast"``) and reference;
* the plan with the plate (``+ F_o``), compiled and reference: ms per plan, steps, us per step, and the
  compiled occluder plan's time over the compiled plain plan's (``{planner}_occluder_over_plain``, same run);
* one evaluation of ``F_o`` (projection, convex hull, distances, Jacobians) in us;
* the global planner (``global_plan_ms``, strategy ``"global"``: search + field refinement) and the field and
  ``"auto"`` on trial 9 of ``configs/sweeps/occluders.toml`` (the field stalls against the plate there).

It prints and never asserts on timings::

    .venv/bin/python experiments/benchmarks/plan_occlusion.py [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from _report import report

from vsplan.cases import paper_case
from vsplan.geometry import inv_pose
from vsplan.planning import plan_known_target, plan_planar_target
from vsplan.planning.known import KnownTargetModel
from vsplan.planning.occlusion import box_vertices, occluder_pose, occlusion_potential

CASE = paper_case()
K = CASE.intrinsics.K
SIZE = CASE.intrinsics.image_size
#: configs/paper/fig5_occluder.toml's plate, target frame (m).
PLATE = box_vertices((0.04, 0.04, 0.0), occluder_pose((-0.125, -0.0645, -0.2625)))


def _time(f, repeats: int) -> tuple[float, object]:
    out, ts = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true", help="print one JSON object of named figures on stdout")
    args = ap.parse_args()
    poses = {"iMo": inv_pose(CASE.gMi) @ CASE.gMo, "gMo": CASE.gMo}
    gX = PLATE @ CASE.gMo[:3, :3].T + CASE.gMo[:3, 3]
    planners = {
        "known": lambda **kw: plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE, **poses,
                                                occluders=kw.pop("occ", None) and [PLATE], **kw),
        "planar": lambda **kw: plan_planar_target(CASE.s_init, CASE.s_goal, K, SIZE, CASE.d_star,
                                                  occluders=kw.pop("occ", None) and [gX], **kw),
    }  # fmt: skip
    with report(args.json) as figures:
        print(f"{'planner':8s} {'case':26s} {'ms/plan':>9s} {'steps':>6s} {'us/step':>8s}  status")
        cases = (("no occluder, fast", {"implementation": "fast"}),
                 ("no occluder, reference", {"implementation": "reference"}),
                 ("plate, fast", {"occ": True, "implementation": "fast"}),
                 ("plate, reference", {"occ": True, "implementation": "reference"}))  # fmt: skip
        for name, plan in planners.items():
            plan(implementation="fast")  # warm the compiled kernel
            for case, kw in cases:
                dt, res = _time(lambda kw=kw, plan=plan: plan(strategy="field", **dict(kw)), args.repeats)
                steps = len(res.upsilon)
                print(f"{name:8s} {case:26s} {dt * 1e3:9.1f} {steps:6d} {dt / steps * 1e6:8.1f}  {res.status}")
                key = case.replace(",", "").replace(" ", "_")
                figures[f"{name}_{key}_ms"] = dt * 1e3
                figures[f"{name}_{key}_steps"] = steps
            ratio = figures[f"{name}_plate_fast_ms"] / figures[f"{name}_no_occluder_fast_ms"]
            figures[f"{name}_occluder_over_plain"] = ratio
            print(f"{name:8s} occluder plan / plain plan (compiled): x{ratio:.2f}")
        gP = CASE.model_points @ CASE.gMo[:3, :3].T + CASE.gMo[:3, 3]
        model = KnownTargetModel(gP, K)
        pot = occlusion_potential([gX], K, SIZE[0], margin_px=200.0)
        ups = np.array([0.1, 0.2, 0.05, 0.3, 0.5, 0.8])
        p, depth, R = model.features(ups)
        n = 300
        t0 = time.perf_counter()
        for _ in range(n):
            pot._memo.clear()
            pot.force(model, ups, p, depth, R)
        us = (time.perf_counter() - t0) / n * 1e6
        print(f"one F_o evaluation (1 plate, 4 marks): {us:.0f} us")
        figures["force_us"] = us
        _global_figures(figures, args.repeats)


def _global_figures(figures: dict, repeats: int) -> None:
    """The global planner (plan.strategy, vsplan.planning.global_search): trial 9 of configs/sweeps/
    occluders.toml, where the plate blocks the straight path and the field stalls (known target)."""
    from pathlib import Path

    from vsplan.sweep.backends import knowledge
    from vsplan.sweep.occluders import trial_occluders, with_occluders
    from vsplan.sweep.scenarios import draw_scenario
    from vsplan.sweep.sweep_config import load_sweep_config

    cfg = load_sweep_config(Path(__file__).resolve().parents[2] / "configs" / "sweeps" / "occluders.toml")
    sc = draw_scenario(cfg, 9)
    kn = with_occluders(knowledge(sc, cfg), sc, trial_occluders(cfg, sc))
    for strategy in ("field", "global", "auto"):
        dt, res = _time(lambda strategy=strategy: plan_known_target(
            kn.model_points, sc.s_init, sc.s_goal, kn.K_hat, kn.image_size, occluders=list(kn.occluders),
            strategy=strategy, rng=np.random.default_rng(0), **cfg.plan.occlusion_options(),
            **cfg.plan.options(kn.image_size[0])), repeats)  # fmt: skip
        print(
            f"occluders.toml trial 9, known, strategy {strategy:6s}: {dt * 1e3:9.1f} ms, {len(res.upsilon)} steps, "
            f"{res.status}"
        )
        name = "global_plan_ms" if strategy == "global" else f"trial9_{strategy}_plan_ms"
        figures[name] = dt * 1e3


if __name__ == "__main__":
    main()
