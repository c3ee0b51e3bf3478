"""Plan the paper's case both ways with the library API and plot the planned image trajectories.

    python examples/plan_and_plot.py [--out planned.png] [--show]

The scene is the paper's (sec. 5): four marks on a 15 cm square, 0.4 m in front of the desired camera, the
initial camera displaced by t = (300, 550, 120) mm, u theta = (28, 78, 147) deg (``vsplan.cases``).
Both planners of Mezouar & Chaumette (ICRA 2000) run on the exact image points:

* ``plan_known_target`` (sec. 2): the target model is known, Upsilon = (t, u theta) of the camera;
* ``plan_planar_target`` (sec. 3): only the images are known, Upsilon is recovered from the homography
  (Eq. 6) up to the scale d*, which does not change the image trajectories.

Each plan is Eq. (1)'s descent on the attractive potential (Eq. 2) plus the field-of-view barrier (Eq. 3);
the figure shows every point's planned image trajectory, the initial (o) and desired (x) points and the
image border. Runs headless (matplotlib's Agg backend) unless ``--show`` is given.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib
import numpy as np

from vsplan.cases import paper_case
from vsplan.planning import PlanResult, plan_known_target, plan_planar_target


def plan_both(width: int = 640, height: int = 480) -> tuple[PlanResult, PlanResult, object]:
    """Known-target and planar-target plans of the paper's case; returns ``(known, planar, case)``."""
    case = paper_case(width, height)
    K, size = case.intrinsics.K, (width, height)
    alpha = 50.0 * width / 640.0  # the barrier's influence distance (px), vsplan's default
    known = plan_known_target(case.model_points, case.s_init, case.s_goal, K, size, alpha=alpha)
    planar = plan_planar_target(case.s_init, case.s_goal, K, size, case.d_star, alpha=alpha)
    return known, planar, case


def plot(known: PlanResult, planar: PlanResult, case, out: Path | None, show: bool = False) -> None:
    """Two panels of planned image trajectories (px), image border drawn, v axis pointing down."""
    if not show:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w, h = case.intrinsics.image_size
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    for ax, plan, title in ((axes[0], known, "known target (sec. 2)"), (axes[1], planar, "planar target (sec. 3)")):
        ax.add_patch(plt.Rectangle((0, 0), w, h, fill=False, color="k", lw=1.2))
        for j in range(plan.features.shape[1]):
            ax.plot(plan.features[:, j, 0], plan.features[:, j, 1], lw=1.2, label=f"point {j}")
        ax.plot(case.s_init[:, 0], case.s_init[:, 1], "o", mfc="none", mec="k", label="initial")
        ax.plot(case.s_goal[:, 0], case.s_goal[:, 1], "x", color="k", label="desired")
        ax.set_xlim(-0.1 * w, 1.1 * w)
        ax.set_ylim(1.1 * h, -0.1 * h)
        ax.set_aspect("equal")
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.set_title(
            f"{title}: {plan.status}, {plan.steps} steps, min margin {plan.margin_px.min():.0f} px", fontsize=9
        )
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Planned image trajectories, paper case (Mezouar & Chaumette, ICRA 2000)")
    fig.tight_layout()
    if out is not None:
        fig.savefig(out, dpi=110)
    if show:
        plt.show()
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("planned_trajectories.png"), help="PNG to write")
    parser.add_argument("--show", action="store_true", help="open a window (interactive backend)")
    args = parser.parse_args(argv)
    known, planar, case = plan_both()
    for name, plan in (("known target", known), ("planar target", planar)):
        end = np.abs(plan.features[-1] - case.s_goal).max()
        print(
            f"{name}: {plan.status}, {plan.steps} steps, endpoint within {end:.2f} px of the desired points, "
            f"min image margin {plan.margin_px.min():.1f} px"
        )
    plot(known, planar, case, args.out, args.show)
    print(f"wrote {args.out}")
    return 0 if known.converged and planar.converged else 1


if __name__ == "__main__":
    raise SystemExit(main())
