"""configs/paper/fig5_occluder{,_no_avoidance}.toml through the pipeline at 320x240 (CI size).

The same scene as the 640x480 cases (the focal length scales with the width, so the cameras see the same
views at half the pixels); the occluder is a rendered PyBullet plate. With the occlusion potential the run
converges and every mark is detected in every rendered frame (re-rendered here from the logged camera
poses); without it, mark 2 passes behind the plate and the run loses it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from vsplan.cli import app
from vsplan.config import load_config
from vsplan.logging import read_mcap
from vsplan.sim.rendering import Renderer
from vsplan.stages.analyze import compute_metrics
from vsplan.stages.common import scene_from_config
from vsplan.vision.blobs import detect_blobs

pytestmark = pytest.mark.slow

PAPER = Path(__file__).resolve().parents[1] / "configs" / "paper"
SMALL = ["--set", "camera.width=320", "--set", "camera.height=240", "--set", "camera.fx=400.0",
         "--set", "camera.fy=400.0", "--set", "logging.image_every=0"]  # fmt: skip


def run(out: Path, name: str) -> dict:
    runner = CliRunner()
    for stage in ("calibrate", "plan", "servo"):
        res = runner.invoke(app, [stage, "--config", str(PAPER / f"{name}.toml"), "--out", str(out), "-q", *SMALL])
        assert res.exit_code == 0, f"{stage} {name}: exit {res.exit_code}: {res.output}"
    return compute_metrics(out)[0]


def test_fig5_occluder_converges_with_every_mark_seen(tmp_path):
    m = run(tmp_path, "fig5_occluder")
    assert m["plan_status"] == "converged" and m["outcome"] == "converged", m["outcome_message"]
    # True mark centres stay clear of the plate's silhouette: measured 24.5 px at 320x240 (50.7 at 640x480);
    # a disk is <= 12 px in radius at 320x240, so > 12 px means no disk is clipped.
    assert m["min_occluder_margin_px"] > 12.0
    assert m["first_occluded_frame"] is None
    # Measured in the rendered images: every 5th logged camera pose, re-rendered with and without the plate,
    # shows the same 4 disks (same areas and centroids: none is even partly hidden).
    cfg = load_config(
        PAPER / "fig5_occluder.toml",
        {"camera.width": 320, "camera.height": 240, "camera.fx": 400.0, "camera.fy": 400.0},
    )
    bare = cfg.model_copy(update={"scene": cfg.scene.model_copy(update={"occluders": []})})
    wMc = read_mcap(tmp_path / "servo.mcap").array("/servo/state", "wMc").reshape(-1, 4, 4)
    wMc = wMc[np.all(np.isfinite(wMc.reshape(len(wMc), -1)), axis=1)]
    with_plate, without = scene_from_config(cfg), scene_from_config(bare)
    try:
        r1 = Renderer(with_plate.world.client, with_plate.intrinsics)
        r0 = Renderer(without.world.client, without.intrinsics)
        for M in wMc[::5]:
            b1, b0 = detect_blobs(r1.render(M)), detect_blobs(r0.render(M))
            assert len(b1) == 4
            assert sorted(b.area for b in b1) == sorted(b.area for b in b0)
            c1 = np.array(sorted(tuple(b.centroid) for b in b1))
            c0 = np.array(sorted(tuple(b.centroid) for b in b0))
            assert np.abs(c1 - c0).max() < 1e-9
    finally:
        with_plate.close()
        without.close()


def test_fig5_occluder_without_avoidance_loses_mark_2_behind_the_plate(tmp_path):
    m = run(tmp_path, "fig5_occluder_no_avoidance")
    assert m["plan_status"] == "converged"  # the plan of fig5_known_target: it ignores the plate
    assert m["outcome"] == "feature_lost", m["outcome_message"]
    assert "mark 2" in m["outcome_message"]
    # the centre of mark 2 goes behind the plate one frame before the loss (measured at 640x480: 237, 238)
    assert m["first_occluded_frame"] is not None
    assert 0 <= m["outcome_frame"] - m["first_occluded_frame"] <= 3
    assert m["min_occluder_margin_px"] < 0
