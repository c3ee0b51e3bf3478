"""The nine paper cases, ``configs/paper/*.toml``, through the pipeline: the outcomes the README's table states.

Each config is run as a user runs it (``vsplan calibrate``, ``plan``, ``servo`` on the PyBullet gantry at
640x480, rendered images, blob centroids, 25 Hz) and its metrics are computed from the logs by the analysis
stage (:func:`vsplan.stages.analyze.compute_metrics`, the numbers of ``figures/summary.md``). The only
override is ``logging.image_every = 0`` (no JPEG frames in the log), which changes no result. The figures
themselves are left to ``make reproduce-figures``.

Expected values are the README's (``make reproduce-figures``, measured on this machine with the locked
versions of ``constraints.txt``); every bound below says the measured value and why its margin.
The renderer, the detection and the kinematic robot are deterministic, so the frame at which a baseline loses
a mark is exact; one frame of margin covers a mark that touches the border within a rounding of the threshold.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from vsplan.cli import app
from vsplan.sim.scene import build_paper_scene
from vsplan.sim.views import capture_views
from vsplan.stages.analyze import compute_metrics

pytestmark = pytest.mark.slow

PAPER = Path(__file__).resolve().parents[1] / "configs" / "paper"
QUIET_LOG = ["--set", "logging.image_every=0"]

#: README table, lost cases: case -> control iterations (frames) until a mark touched the border.
LOST = {
    "fig4c_no_repulsion": 30,
    "ibvs_current": 14,
    "ibvs_desired": 26,
    "ibvs_mean": 13,
    "pbvs": 8,
}
CONVERGED = ("fig5_known_target", "fig6_planar", "fig7_planar_20pct_error", "vs25d")
#: README, "Planning around an occluder": the Fig. 5 case with a plate on mark 2's straight path, with and
#: without the occlusion potential (configs/paper/fig5_occluder*.toml).
OCCLUDER = {"fig5_occluder": "converged", "fig5_occluder_no_avoidance": "feature_lost"}
#: Fig. 6 and Fig. 7 with a fiducial marker (target.kind = "aruco"): max tracking error measured 0.22 / 4.65 px.
FIDUCIAL = {"fig6_planar_aruco": 1.0, "fig7_planar_20pct_error_aruco": 5.0}


def run_config(out: Path, name: str, extra: list[str] | None = None) -> dict:
    """calibrate -> plan -> servo of ``configs/paper/<name>.toml`` into ``out``; the analysis metrics."""
    runner = CliRunner()
    for stage in ("calibrate", "plan", "servo"):
        args = [stage, "--config", str(PAPER / f"{name}.toml"), "--out", str(out), "-q", *QUIET_LOG, *(extra or [])]
        res = runner.invoke(app, args)
        assert res.exit_code == 0, f"{stage} {name}: exit {res.exit_code}: {res.output}"
    metrics, _ = compute_metrics(out)
    print(
        f"\n{name}: {metrics['outcome']} at frame {metrics['outcome_frame']} ({metrics['iterations']} control "
        f"iterations): {metrics['outcome_message']}; "
        f"final {metrics['final_feature_error_px']} px, {metrics['final_translation_error_mm']} mm, "
        f"{metrics['final_rotation_error_deg']} deg; max tracking {metrics['max_tracking_error_px']} px; "
        f"min margin {metrics['min_image_margin_px']} px (planned {metrics['planned_min_image_margin_px']}); "
        f"retreat {metrics['camera_retreat_m']} m"
    )
    return metrics


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    cache: dict[str, dict] = {}

    def get(name: str) -> dict:
        if name not in cache:
            cache[name] = run_config(tmp_path_factory.mktemp(name), name)
        return cache[name]

    return get


def test_every_paper_config_has_a_stated_outcome():
    assert sorted(p.stem for p in PAPER.glob("*.toml")) == sorted([*LOST, *CONVERGED, *OCCLUDER, *FIDUCIAL])


@pytest.mark.parametrize("name", sorted(FIDUCIAL))
def test_fiducial_cases_converge_and_track_the_plan(paper_run, name):
    """Issue 23: the planar planner's Fig. 6 / Fig. 7 cases with an ArUco marker converge in the rendered loop
    within the configs' tolerance, tracking the plan within the bound of their disk twins (1 px, 5 px)."""
    m = paper_run(name)
    assert m["outcome"] == "converged", m["outcome_message"]
    assert m["final_translation_error_mm"] <= 2.0 and m["final_rotation_error_deg"] <= 0.2
    assert m["max_tracking_error_px"] < FIDUCIAL[name], m["max_tracking_error_px"]


@pytest.mark.parametrize("name", sorted(LOST))
def test_lost_cases_lose_a_mark_at_the_stated_frame(paper_run, name):
    """README: IBVS (L desired / current / mean) and PBVS lose a mark within 1.1 s (8 to 26 frames);
    without the repulsive potential (Fig. 4c) the servo loses a mark after 30 frames (its reference starts
    from rest, vsplan.control.timing)."""
    m = paper_run(name)
    assert m["outcome"] == "feature_lost", m["outcome_message"]
    assert "left the image" in m["outcome_message"]  # a mark really reached the border, not a tracking glitch
    assert abs(m["iterations"] - LOST[name]) <= 1, m["iterations"]
    if name != "fig4c_no_repulsion":
        assert 8 <= m["iterations"] <= 26


def test_fig4c_planned_features_leave_the_image_by_321_px(paper_run):
    m = paper_run("fig4c_no_repulsion")
    assert m["plan_status"] == "converged"  # the attractive potential alone reaches the goal ...
    # ... through points outside the image: measured -321.1 px; 5 px covers the detection of s_init (0.1 px)
    assert -326.0 < m["planned_min_image_margin_px"] < -316.0
    assert m["max_tracking_error_px"] < 1.0  # it tracked the plan (0.22 px) until the mark left


def test_ibvs_current_with_true_depths_retreats_into_the_joint_limit(tmp_path):
    """README: IBVS with the current L and the true depths retreats 0.50 m (0.81 -> 1.31 m from the target)
    and hits the gantry's y joint limit (0.8 m) after 22 frames."""
    m = run_config(tmp_path, "ibvs_current", ["--set", "servo.ibvs_depth=true_depth"])
    assert m["outcome"] == "joint_limit", m["outcome_message"]
    assert "'y'" in m["outcome_message"]
    assert abs(m["iterations"] - 22) <= 1, m["iterations"]
    # measured 0.814 -> 1.31 m; 0.02 m is the camera's motion in one frame near the limit (0.5 m/s x 0.04 s)
    assert m["initial_distance_m"] == pytest.approx(0.814, abs=0.005)
    assert m["camera_retreat_m"] == pytest.approx(0.50, abs=0.02)


@pytest.mark.parametrize("name", CONVERGED)
def test_converged_cases_reach_the_goal_in_view(paper_run, name):
    """README: the planned method (Fig. 5 known target, Fig. 6 planar, Fig. 7 planar with +20 % on the
    intrinsics and d*) and 2.5D visual servoing converge on the paper's displacement."""
    m = paper_run(name)
    assert m["outcome"] == "converged", m["outcome_message"]
    # The convergence rule (0.5 px, 2 mm, 0.2 deg: the configs' defaults) is checked on the logs again.
    assert m["final_feature_error_px"] <= 0.5
    assert m["final_translation_error_mm"] <= 2.0
    assert m["final_rotation_error_deg"] <= 0.2
    assert m["camera_retreat_m"] < 0.01  # no retreat (measured 0.0 m for all four)
    # A disk (radius <= 24 px at 640x480) never touched the border: measured minimum margins 50.7 / 50.5 /
    # 46.5 / 25.2 px (true mark centres); a disk touches the border below ~24 px.
    assert m["min_image_margin_px"] > 24.0


@pytest.mark.parametrize(
    ("name", "max_tracking_px"),
    [
        # exact calibration: measured 0.26 / 0.20 px; the target is <= 1 px
        ("fig5_known_target", 1.0),
        ("fig6_planar", 1.0),
        # +20 % on K and d*: measured 4.93 px with the integral carried along with the feed-forward (the
        # default; 5.86 px with the plain integral, 12.07 px with the paper's proportional law) on the plan whose
        # barrier keeps the disks' image radius off the border; the H1 floor is ~4.4-4.6 px. 5.0 px is the
        # issue's target, 0.07 px above the measured value (the observer's shaped process noise costs this case
        # 0.2 px: docs/DESIGN.md, hazards).
        ("fig7_planar_20pct_error", 5.0),
    ],
)
def test_planned_cases_track_the_plan(paper_run, name, max_tracking_px):
    m = paper_run(name)
    assert m["plan_status"] == "converged"
    assert m["max_tracking_error_px"] <= max_tracking_px
    # the barrier (alpha = 50 px) keeps the planned centres 49.3-49.4 px inside the image (measured)
    assert m["planned_min_image_margin_px"] > 30.0  # smooth barrier: measured 39.3 / 35.8 / 35.6 px
    if name == "fig7_planar_20pct_error":
        assert m["max_tracking_error_px"] > 2.0  # the 20 % errors are really there


def test_measured_views_are_the_documented_images():
    with build_paper_scene(640, 480, robot="gantry") as scene:
        views = capture_views(scene, keep_images=False)
    # docs/paper_case.md: initial points (rounded to 0.1 px, perspective bias ~0.1 px) and desired square
    np.testing.assert_allclose(
        views.s_init, [[371.6, 420.8], [224.7, 404.8], [280.3, 308.5], [410.8, 315.7]], atol=0.35
    )
    np.testing.assert_allclose(views.s_goal, [[170, 90], [470, 90], [470, 390], [170, 390]], atol=0.2)


@pytest.mark.parametrize("name", sorted(OCCLUDER))
def test_occluder_cases_have_the_stated_outcome(paper_run, name):
    """README: with the occlusion potential the plan goes around the plate and the run converges, the true
    mark centres >= 59.4 px (measured) from its silhouette (a disk is <= 24 px in radius); without it, mark 2's
    centre goes behind the plate at frame 102 and the tracker loses it at frame 103 (measured; 109 / 110 on the plan
    whose barrier ignored the disks' radius)."""
    m = paper_run(name)
    assert m["plan_status"] == "converged"
    assert m["outcome"] == OCCLUDER[name], m["outcome_message"]
    if name == "fig5_occluder":
        assert m["first_occluded_frame"] is None
        assert m["min_occluder_margin_px"] > 24.0
        assert m["final_feature_error_px"] <= 0.5
    else:
        assert "mark 2 not detected" in m["outcome_message"]
        assert abs(m["first_occluded_frame"] - 102) <= 1 and abs(m["outcome_frame"] - 103) <= 1
