"""Figures of `vsplan analyze`: Fig. 4(a)/(b) from plan.mcap, legends on panel (d), titles with the case name."""

from __future__ import annotations

import shutil
from pathlib import Path

from vsplan.stages.analyze import compute_metrics, run_analyze
from vsplan.stages.figures import error_legend_handles


def test_panel_d_legend_names_points_and_coordinates() -> None:
    labels = [h.get_label() for h in error_legend_handles(4)]
    assert labels == ["point 0", "point 1", "point 2", "point 3", "u", "v"]
    styles = [h.get_linestyle() for h in error_legend_handles(4)[-2:]]
    assert styles == ["-", "--"]  # u solid, v dashed, as the curves are drawn


def test_analyze_writes_fig4ab_and_titles_with_the_case_name(small_planar_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "renamed_directory"
    shutil.copytree(small_planar_run, run)
    _, series = compute_metrics(run)
    assert series["case"] == "small_planned_planar"  # the config's name, not the directory's
    init, goal = series["images"]  # the initial and desired images of plan.mcap
    assert init.shape == goal.shape == (240, 320, 3) and (init != goal).any()
    run_analyze(run, force=True)
    for name in ("figure.png", "initial_desired_images.png", "planned_trajectories.png"):
        data = (run / "analyze" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, name
