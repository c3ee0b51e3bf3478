"""Golden-log regression: the configs/ci cases through every stage, compared with tests/golden/.

Each case (``configs/ci/<case>.toml``: 320x240, short runs, no images logged) runs calibrate -> plan -> servo
-> analyze in-process. The decoded topics are loaded into DataFrames (:func:`vsplan.logging.topic_frame`),
reduced to the numeric columns that matter and subsampled (:data:`TOPICS`), and compared with
``tests/golden/<case>/<topic>.csv``; ``analyze/metrics.json`` is compared with
``tests/golden/<case>/metrics.json``. A failure names the case, the topic and (pandas) the column.

``make update-golden`` (``VSPLAN_UPDATE_GOLDEN=1``) rewrites the goldens instead of comparing: do it on
purpose, and review the diff.

Tolerances (absolute, with ``rtol = 1e-9`` on top). On one machine the pipeline is bit-identical run to
run (``tests/test_determinism.py`` checks it exactly): TinyRenderer rasterizes deterministically, the blob
centroids are sums over pixels, the robot is kinematic, and the only randomness is seeded. Across
numpy / OpenCV / BLAS builds, floating-point reassociation moves values by ~1e-12 relative (1e-9 px on
a 300 px coordinate), and nothing is chaotic: the closed loop is contracting. One pixel rendered
differently moves a centroid by ~1 / blob area ~ 5e-3 px, which must not pass silently. Hence:

* pixels (features, errors, margins, intrinsics): ``1e-6 px`` -- 1e3 above build noise, 1e3 below a pixel flip;
* millimetres and degrees (pose errors, hand-eye error): ``1e-6``;
* SI values (twist m/s and rad/s, Upsilon m and rad, depths, rho, distances): ``1e-8`` (a 1e-6 px feature
  change moves the twist by ~ lam Z / f * 1e-6 = 1e-8 m/s);
* integers, booleans and strings (frame index, ``lost``, outcome, the tracking law's ``phase``): exact.

The metrics (``metrics.json``) are summaries of the same values (max, min, last), computed through
``nanmax`` and norms: ``rtol = 1e-6``, ``atol = 1e-5`` in their own units; ``wall_time_s`` is ignored.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pandas.testing as pdt
import pytest
from _reliability import GOLDEN, ci_config, run_stages

from vsplan.logging import read_mcap, topic_frame

UPDATE = os.environ.get("VSPLAN_UPDATE_GOLDEN", "") not in ("", "0")

#: case -> topics compared (baselines have no plan topics).
CASES = {
    "planned_known": ["/calibrate/result", "/plan/features", "/plan/state", "/servo/state", "/servo/outcome"],
    "planned_known_10pct": [
        "/calibrate/result", "/plan/features", "/plan/state", "/servo/state", "/servo/outcome",
    ],
    "planned_planar_20pct": [
        "/calibrate/result", "/plan/features", "/plan/state", "/servo/state", "/servo/outcome",
    ],
    "ibvs_desired_paper": ["/calibrate/result", "/servo/state", "/servo/outcome"],
    "pbvs_small": ["/calibrate/result", "/servo/state", "/servo/outcome"],
}  # fmt: skip

#: topic -> (stage log, keep every n-th row (and the last), column patterns kept).
TOPICS: dict[str, tuple[str, int, list[str]]] = {
    "/calibrate/result": ("calibrate", 1, [
        r"K_estimated\[[0245]\]", r"K_used\[[0245]\]", "rms_reprojection_px", "n_detected",
        r"eMc_estimated\[([0-9]|1[01])\]", "hand_eye_error_mm", "hand_eye_error_deg", "d_star_hat_m",
    ]),
    "/plan/features": ("plan", 10, ["k", "path_parameter", r"s_star\[\d+\]", r"z_star_m\[\d+\]", r"rho\[\d+\]"]),
    "/plan/state": ("plan", 10, ["k", r"upsilon\[\d\]", "margin_px", "step_length"]),
    "/servo/state": ("servo", 5, [
        "k", r"s\[\d+\]", r"s_star\[\d+\]", "error_px", "tracking_error_px", r"twist\[\d\]",
        "translation_error_mm", "rotation_error_deg", "projected_margin_px", "distance_m", "lost", "phase",
    ]),
    "/servo/outcome": ("servo", 1, [
        "outcome", "frame", "final_error_px", "final_translation_error_mm", "final_rotation_error_deg",
        "max_tracking_error_px", "min_margin_px", "iterations",
    ]),
}  # fmt: skip

RTOL = 1e-9
ATOL_PX = 1e-6
ATOL_MM_DEG = 1e-6
ATOL_SI = 1e-8
EXACT = re.compile(r"^(k|frame|iterations|n_detected|lost|outcome|phase)$")
MM_DEG = re.compile(r"(_mm|_deg)$")
SI = re.compile(r"^(twist|upsilon|eMc_estimated|z_star_m|rho)\[|^(distance_m|d_star_hat_m|path_parameter|step_length)$")
METRICS_RTOL = 1e-6
METRICS_ATOL = 1e-5
METRICS_IGNORED = {"wall_time_s"}


def column_tolerance(column: str) -> tuple[str, float]:
    """``(group, atol)`` of a golden column (see the module docstring); group ``exact`` has atol 0."""
    if EXACT.match(column):
        return "exact", 0.0
    if SI.search(column):
        return "si", ATOL_SI
    if MM_DEG.search(column):
        return "mm_deg", ATOL_MM_DEG
    return "px", ATOL_PX


def golden_path(case: str, topic: str) -> Path:
    """``tests/golden/<case>/<topic without the slashes>.csv``."""
    return GOLDEN / case / (topic.strip("/").replace("/", "_") + ".csv")


def reduce_frame(frame: pd.DataFrame, topic: str) -> pd.DataFrame:
    """The golden view of a topic: the kept columns, every n-th row and the last, indexed by row number."""
    _, step, patterns = TOPICS[topic]
    cols = [c for c in frame.columns if any(re.fullmatch(p, c) for p in patterns)]
    rows = sorted(set(range(0, len(frame), step)) | ({len(frame) - 1} if len(frame) else set()))
    out = frame.iloc[rows][cols].copy()
    out.index = pd.Index(rows, name="row")
    if "lost" in out:
        out["lost"] = out["lost"].astype(bool)
    return out


def write_golden(path: Path, frame: pd.DataFrame) -> None:
    """Write a golden CSV (12 significant digits: 1e-12 relative, far below the tolerances)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    frame.to_csv(path, float_format="%.12g")


def read_golden(path: Path) -> pd.DataFrame:
    """Read a golden CSV back."""
    if not path.exists():
        raise AssertionError(f"{path}: golden file missing; run `make update-golden` (and review the diff)")
    frame = pd.read_csv(path, index_col="row")
    if "phase" in frame:  # the frame after the outcome has no control phase: "" (written as an empty field)
        frame["phase"] = frame["phase"].fillna("")
    return frame


def assert_matches_golden(case: str, topic: str, got: pd.DataFrame, want: pd.DataFrame) -> None:
    """Compare a reduced topic with its golden; the message starts with ``"<case> <topic>: "``.

    The common rows are compared first (so a changed value is named by its column even when the run's
    length changed too), then the row sets.
    """
    prefix = f"{case} {topic}: "
    missing = [c for c in want.columns if c not in got.columns]
    extra = [c for c in got.columns if c not in want.columns]
    if missing or extra:
        raise AssertionError(f"{prefix}columns differ from the golden: missing {missing}, unexpected {extra}")
    common = want.index.intersection(got.index)
    groups: dict[str, list[str]] = {}
    for c in want.columns:
        groups.setdefault(column_tolerance(c)[0], []).append(c)
    for group, cols in groups.items():
        atol = column_tolerance(cols[0])[1]
        kw = {"check_exact": True} if group == "exact" else {"check_exact": False, "rtol": RTOL, "atol": atol}
        try:
            pdt.assert_frame_equal(got.loc[common, cols], want.loc[common, cols], check_dtype=False, **kw)
        except AssertionError as err:
            tol = "exact" if group == "exact" else f"atol {atol:g}, rtol {RTOL:g}"
            raise AssertionError(f"{prefix}{err} [{group} tolerance: {tol}]") from None
    if not want.index.equals(got.index):
        raise AssertionError(
            f"{prefix}the run has {len(got)} golden rows (last row {got.index.max()}), the golden "
            f"{len(want)} (last row {want.index.max()}): the run's length changed"
        )


def compare_topic(case: str, topic: str, run_dir: Path, update: bool = False) -> None:
    """Reduce ``topic`` of the run and compare it with (or, with ``update``, write) its golden."""
    stage = TOPICS[topic][0]
    got = reduce_frame(topic_frame(read_mcap(run_dir / f"{stage}.mcap"), topic), topic)
    path = golden_path(case, topic)
    if update:
        write_golden(path, got)
    assert_matches_golden(case, topic, got, read_golden(path))


def _metrics_of(run_dir: Path) -> dict:
    m = json.loads((run_dir / "analyze" / "metrics.json").read_text())
    return {k: v for k, v in m.items() if k not in METRICS_IGNORED}


def compare_metrics(case: str, run_dir: Path, update: bool = False) -> None:
    """Compare ``analyze/metrics.json`` with its golden (numbers within the metrics tolerances)."""
    got = _metrics_of(run_dir)
    path = GOLDEN / case / "metrics.json"
    if update:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(got, indent=2) + "\n")
    if not path.exists():
        raise AssertionError(f"{path}: golden file missing; run `make update-golden` (and review the diff)")
    want = json.loads(path.read_text())
    if got.keys() != want.keys():
        raise AssertionError(f"{case} metrics.json: keys differ: {sorted(set(got) ^ set(want))}")
    for key, w in want.items():
        g = got[key]
        numeric = isinstance(w, int | float) and not isinstance(w, bool)
        if numeric and isinstance(g, int | float) and not isinstance(g, bool):
            ok = math.isclose(g, w, rel_tol=METRICS_RTOL, abs_tol=METRICS_ATOL)
        else:
            ok = g == w
        if not ok:
            raise AssertionError(f"{case} metrics.json: {key}: got {g!r}, golden {w!r}")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory):
    """Run directory of a case, computed once per module on first use."""
    base = tmp_path_factory.mktemp("regression")
    done: dict[str, Path] = {}

    def get(case: str) -> Path:
        if case not in done:
            done[case] = run_stages(ci_config(case), base / case)
        return done[case]

    return get


@pytest.mark.parametrize(("case", "topic"), [(c, t) for c, topics in CASES.items() for t in topics])
def test_topic_matches_golden(runs, case, topic):
    compare_topic(case, topic, runs(case), update=UPDATE)


@pytest.mark.parametrize("case", list(CASES))
def test_metrics_match_golden(runs, case):
    compare_metrics(case, runs(case), update=UPDATE)


def test_the_cases_end_as_documented(runs):
    """The goldens hold what the configs' comments promise (a golden made from a broken run would not)."""
    expected = {"planned_known": "converged", "planned_known_10pct": "converged", "planned_planar_20pct": "converged",
                "ibvs_desired_paper": "feature_lost", "pbvs_small": "converged"}  # fmt: skip
    for case, outcome in expected.items():
        assert json.loads((GOLDEN / case / "metrics.json").read_text())["outcome"] == outcome, case
        assert _metrics_of(runs(case))["outcome"] == outcome, case


def test_a_changed_control_gain_fails_naming_topic_and_column(runs, tmp_path):
    """servo.tracking_gain 8 -> 6 on planned_known: the comparison fails and names /servo/state and a column."""
    base = runs("planned_known")
    out = tmp_path / "gain6"
    out.mkdir()
    for name in ("calibrate.mcap", "plan.mcap"):
        shutil.copy(base / name, out / name)
    run_stages(ci_config("planned_known"), out, stages=("servo",), overrides={"servo.tracking_gain": 6.0})
    with pytest.raises(AssertionError) as info:
        compare_topic("planned_known", "/servo/state", out)
    text = str(info.value)
    assert text.startswith("planned_known /servo/state: "), text
    assert re.search(r'column name="[^"]+"', text), text
    compare_topic("planned_known", "/plan/features", out)  # the plan was not touched: still equal


def test_the_final_phase_runs_in_the_golden(runs):
    """planned_known_10pct tracks the plan, then servos on the final reference with ``final_gain``: measured
    32 frames "track" and 29 "final". The integral tracking law leaves ~0.5 px at the end of the path (the
    case's tolerance is 0.1 px), and the desired image, taught over 25 frames, is judged by the windowed
    convergence rule (docs/DESIGN.md, "Convergence under noise"), which needs its window at the goal."""
    phases = read_golden(golden_path("planned_known_10pct", "/servo/state"))["phase"]
    assert (phases == "final").sum() >= 2  # the golden keeps every 5th row: 29 final frames -> 6 rows
    state = topic_frame(read_mcap(runs("planned_known_10pct") / "servo.mcap"), "/servo/state")
    assert (state["phase"] == "track").sum() == 32 and (state["phase"] == "final").sum() == 29


def test_a_changed_final_gain_fails_the_regression(runs, tmp_path):
    """servo.final_gain 1.5 -> 2.0 on planned_known_10pct: the comparison of /servo/state fails (the known-target
    case planned_known converges as its reference ends, so its final phase never runs and could not see it)."""
    base = runs("planned_known_10pct")
    out = tmp_path / "final_gain2"
    out.mkdir()
    for name in ("calibrate.mcap", "plan.mcap"):
        shutil.copy(base / name, out / name)
    run_stages(ci_config("planned_known_10pct"), out, stages=("servo",), overrides={"servo.final_gain": 2.0})
    with pytest.raises(AssertionError) as info:
        compare_topic("planned_known_10pct", "/servo/state", out)
    assert str(info.value).startswith("planned_known_10pct /servo/state: "), str(info.value)
    compare_topic("planned_known_10pct", "/plan/features", out)  # the plan was not touched: still equal


def test_the_pipeline_teaches_the_desired_image(runs):
    """The plan stage measures the desired image as the sweeps do: the mean of ``servo.teach_frames`` (25) frames
    through the sensor model, with the centroid noise it measured (0.0042 px on the paper case; > 0 whenever the
    sensor is on) and the noise-free view of the same camera, which the servo stage's pose criterion uses."""
    from vsplan.stages.plan import load_plan

    planin = load_plan(runs("planned_known"))
    assert planin.teach_frames == 25 and 0.0 < planin.goal_noise_px < 0.05
    assert planin.s_goal_noise_free is not None
    # the mean of 25 frames lies within a few sigma / sqrt(25) of the noise-free view (plus quantization)
    assert np.abs(planin.s_goal - planin.s_goal_noise_free).max() < 0.05
