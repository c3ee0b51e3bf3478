"""Speed of the planners on the paper case (sec. 5): fast (compiled) path vs the reference implementation.

Plans the paper case (``vsplan.cases.paper_case()``) with both planners (known target, sec. 2; planar
target, sec. 3) with the library defaults (smooth barrier, alpha 50 px, 1 px steps), and prints per planner:

* warm whole plans (``plan_known_target`` / ``plan_planar_target``: pose or homography estimation, Eq. (1)
  loop, PlanResult): median ms per plan, us per step, speed-up of ``implementation="fast"`` over
  ``implementation="reference"``;
* the Eq. (1) loop alone (``core.generate_path`` vs ``fast.generate_path_fast``);
* cold-process costs, each in a fresh interpreter: the first fast plan with an empty numba cache (JIT
  compile), the first fast plan with the cache filled (numba import + cache load), the first reference plan;
* an A/B against a baseline commit (``--baseline``, default :data:`BASELINE`, the issue's reference): its
  ``vsplan`` is exported (``git archive``) into a temporary directory, and this tree's and the baseline's warm
  fast plans are timed in fresh interpreters, alternately, ``--ab-rounds`` times; the fastest plan of each side
  over all rounds (the least disturbed on a shared machine) gives ``ab_{planner}_speedup`` (baseline / this).

It prints and never asserts on timings. Runs in about 1-2 min on one core (the baseline compiles its kernel
once)::

    .venv/bin/python experiments/benchmarks/plan_speed.py [--repeats 30] [--no-cold] [--baseline REV] [--json]
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from vsplan.cases import paper_case
from vsplan.geometry import inv_pose, matrix_to_rotvec
from vsplan.homography import planar_motion_from_images
from vsplan.planning import fast, plan_known_target, plan_planar_target
from vsplan.planning.core import PlannerOptions, generate_path
from vsplan.planning.known import KnownTargetModel, estimate_pose
from vsplan.planning.planar import PlanarTargetModel

CASE = paper_case()
K = CASE.intrinsics.K
SIZE = CASE.intrinsics.image_size

# Run in a fresh interpreter: import, first plan (cold), second plan (warm). Prints one JSON line.
COLD_SNIPPET = """
import json, sys, time
t0 = time.perf_counter()
from vsplan.planning import plan_known_target
from vsplan.cases import paper_case
c = paper_case()
t1 = time.perf_counter()
plan = lambda: plan_known_target(c.model_points, c.s_init, c.s_goal, c.intrinsics.K, c.intrinsics.image_size,
                                 implementation=sys.argv[1])
plan()
t2 = time.perf_counter()
plan()
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "first_s": t2 - t1, "second_s": t3 - t2}))
"""

#: The commit the plan-speed target of issue 22 is measured against (main before the kernel's rework).
BASELINE = "11f8a20"

# Run in a fresh interpreter with a given vsplan on sys.path: the warm fast plans of the paper case, fastest and
# median per planner (s). Prints one JSON line.
AB_SNIPPET = """
import json, statistics, sys, time
sys.path.insert(0, sys.argv[1])
from vsplan.cases import paper_case
from vsplan.planning import plan_known_target, plan_planar_target
c = paper_case()
K, size = c.intrinsics.K, c.intrinsics.image_size
plans = {"known": lambda: plan_known_target(c.model_points, c.s_init, c.s_goal, K, size),
         "planar": lambda: plan_planar_target(c.s_init, c.s_goal, K, size, c.d_star)}
import vsplan
out = {"vsplan": vsplan.__file__}
for name, plan in plans.items():
    plan()
    ts = []
    for _ in range(int(sys.argv[2])):
        t0 = time.perf_counter()
        plan()
        ts.append(time.perf_counter() - t0)
    out[name] = [min(ts), statistics.median(ts)]
print(json.dumps(out))
"""


def export_tree(rev: str, dest: Path) -> Path:
    """``vsplan/`` of commit ``rev`` exported into ``dest`` (``git archive``); returns ``dest``."""
    root = Path(__file__).resolve().parents[2]
    data = subprocess.run(["git", "-C", str(root), "archive", rev, "vsplan"], capture_output=True, check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def ab_run(src: Path, repeats: int) -> dict:
    """:data:`AB_SNIPPET` in a fresh interpreter on the ``vsplan`` under ``src``: ``{"vsplan": its file, name: [min,
    median] s}``."""
    out = subprocess.run([sys.executable, "-c", AB_SNIPPET, str(src), str(repeats)], capture_output=True, text=True,
                         check=True, cwd=str(src))  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def ab_compare(args: argparse.Namespace, figures: dict) -> None:
    """The A/B of this tree's fast plans against ``args.baseline``'s (module docstring)."""
    here = Path(__file__).resolve().parents[2]
    with tempfile.TemporaryDirectory(prefix="vsplan-baseline-") as tmp:
        base = export_tree(args.baseline, Path(tmp))
        ab_run(base, 1)  # compiles the baseline's kernels once (cached under tmp)
        best: dict[str, dict[str, list[float]]] = {"this": {}, "base": {}}
        for _ in range(args.ab_rounds):
            for side, src in (("this", here), ("base", base)):
                run = ab_run(src, args.repeats)
                if not run.pop("vsplan").startswith(str(src)):
                    raise RuntimeError(f"the A/B imported another vsplan than {src}")
                for name, (t_min, _) in run.items():
                    best[side].setdefault(name, []).append(t_min)
    print(f"\nA/B against {args.baseline} (fresh interpreters, alternately, {args.ab_rounds} rounds of {args.repeats} "
          "warm plans; fastest plan)")  # fmt: skip
    for name in best["this"]:
        t_this, t_base = min(best["this"][name]), min(best["base"][name])
        figures[f"ab_{name}_ms"] = 1e3 * t_this
        figures[f"ab_{name}_baseline_ms"] = 1e3 * t_base
        figures[f"ab_{name}_speedup"] = t_base / t_this
        print(f"  {name:<8} this {1e3 * t_this:6.3f} ms   {args.baseline} {1e3 * t_base:6.3f} ms", end="")
        print(f"   x{t_base / t_this:5.2f}")


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time (s) of ``fn()`` over ``repeats`` calls, after one untimed call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def planners(implementation: str) -> dict[str, Callable[[], object]]:
    """The two public entry points on the paper case."""
    return {
        "known": lambda: plan_known_target(
            CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE, implementation=implementation
        ),
        "planar": lambda: plan_planar_target(
            CASE.s_init, CASE.s_goal, K, SIZE, CASE.d_star, implementation=implementation
        ),
    }


def loop_inputs() -> dict[str, tuple[object, np.ndarray]]:
    """``(model, Upsilon_0)`` of both planners, built as the entry points build them."""
    iMo = estimate_pose(CASE.model_points, CASE.s_init, K)
    gMo = estimate_pose(CASE.model_points, CASE.s_goal, K)
    gMi = gMo @ inv_pose(iMo)
    gP = CASE.model_points @ gMo[:3, :3].T + gMo[:3, 3]
    motion, _, _ = planar_motion_from_images(CASE.s_goal, CASE.s_init, K)
    return {
        "known": (KnownTargetModel(gP, K), np.concatenate((gMi[:3, 3], matrix_to_rotvec(gMi[:3, :3])))),
        "planar": (
            PlanarTargetModel(CASE.s_goal, motion.n_star, K, CASE.d_star),
            np.concatenate((motion.gtc_over_d, matrix_to_rotvec(motion.gRc))),
        ),
    }


def cold_run(implementation: str, cache_dir: str) -> dict[str, float]:
    """Timings of :data:`COLD_SNIPPET` in a fresh interpreter with ``NUMBA_CACHE_DIR=cache_dir``."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run(
        [sys.executable, "-c", COLD_SNIPPET, implementation], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    """Print the benchmark tables (``--json``: one JSON object of the figures, the tables on stderr)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30, help="timed plans per planner and implementation")
    parser.add_argument("--no-cold", action="store_true", help="skip the fresh-interpreter (cold) measurements")
    parser.add_argument("--json", action="store_true", help="print one JSON object of the figures (table on stderr)")
    parser.add_argument("--baseline", default=BASELINE, help="commit of the A/B (default %(default)s); '' to skip it")
    parser.add_argument("--ab-rounds", type=int, default=3, help="alternating rounds of the A/B")
    args = parser.parse_args()
    from _report import report

    with report(args.json) as figures:
        run(args, figures)


def run(args: argparse.Namespace, figures: dict) -> None:
    """Measure and print; ``plan_known_ms``, ``plan_planar_ms`` (fast, whole plan) ... go into ``figures``."""

    t_warm = fast.warmup()  # first: imports numba, then compiles the kernel or loads it from the cache
    import numba

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}, "
        f"{platform.machine()}, {os.cpu_count()} cpu(s); paper case, library defaults, "
        f"median of {args.repeats}"
    )
    print(f"fast kernel ready in {t_warm:.3f} s in this process (numba import + compile or cache load)\n")

    print("whole plan (entry point)      steps   reference          fast   speed-up")
    for kind in ("known", "planar"):
        ref, fst = planners("reference")[kind], planners("fast")[kind]
        r_ref, r_fast = ref(), fst()
        assert r_ref.steps == r_fast.steps and r_ref.status == r_fast.status  # same path, not a timing check
        t_ref, t_fast = median_seconds(ref, args.repeats), median_seconds(fst, args.repeats)
        n = r_fast.steps
        figures[f"plan_{kind}_ms"] = 1e3 * t_fast
        figures[f"plan_{kind}_reference_ms"] = 1e3 * t_ref
        figures[f"plan_{kind}_steps"] = int(n)
        print(
            f"  {kind:<8} {str(r_fast.status):<18} {n:5d}  {1e3 * t_ref:7.2f} ms {1e6 * t_ref / n:6.1f} us/step"
            f"  {1e3 * t_fast:6.3f} ms {1e6 * t_fast / n:5.2f} us/step  x{t_ref / t_fast:5.1f}"
        )

    print("\nEq. (1) loop only (generate_path)      reference          fast   speed-up")
    opts = PlannerOptions()
    for kind, (model, ups0) in loop_inputs().items():
        n = len(generate_path(model, ups0, K, SIZE, opts)["upsilon"])
        t_ref = median_seconds(lambda m=model, u=ups0: generate_path(m, u, K, SIZE, opts), args.repeats)
        t_fast = median_seconds(lambda m=model, u=ups0: fast.generate_path_fast(m, u, K, SIZE, opts), args.repeats)
        print(
            f"  {kind:<8} {n:5d} steps         {1e3 * t_ref:7.2f} ms {1e6 * t_ref / n:6.1f} us/step"
            f"  {1e3 * t_fast:6.3f} ms {1e6 * t_fast / n:5.2f} us/step  x{t_ref / t_fast:5.1f}"
        )

    if args.baseline:
        ab_compare(args, figures)
    if args.no_cold:
        return
    print("\ncold process (fresh interpreter, known target)   import   1st plan   2nd plan")
    with tempfile.TemporaryDirectory(prefix="vsplan-numba-cache-") as cache:
        rows = [
            ("fast, empty numba cache (JIT compile)", cold_run("fast", cache)),
            ("fast, numba cache filled", cold_run("fast", cache)),
            ("reference", cold_run("reference", cache)),
        ]
    for (label, t), key in zip(rows, ("cold_fast_compile", "cold_fast_cached", "cold_reference"), strict=True):
        figures[f"{key}_first_plan_s"] = t["first_s"]
        print(f"  {label:<44} {t['import_s']:6.3f} s  {t['first_s']:7.3f} s  {1e3 * t['second_s']:7.2f} ms")
    print(
        "  (import: vsplan.planning without numba; the fast path's 1st plan imports numba, then compiles or "
        "loads the kernel)"
    )


if __name__ == "__main__":
    main()
