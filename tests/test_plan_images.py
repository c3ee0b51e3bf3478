"""``vsplan plan --images INIT GOAL --intrinsics FILE``: plans from image files made independently of the planner.

The photographs are rendered by the simulator and written to disk (a marker, disks), or made photograph-like
(a marker warped by the homography of two camera poses onto a textured background, blur, noise); the planned
camera path's first pose is compared with the pose the images were made at.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from _photos import marker_to_image_homography, photo_like
from typer.testing import CliRunner

from vsplan.camera import project_points
from vsplan.cli import app
from vsplan.config import load_config
from vsplan.geometry import inv_pose, matrix_to_rotvec, transform_points
from vsplan.logging import read_mcap
from vsplan.sim.scene import paper_camera_poses
from vsplan.vision.fiducials import MarkerSpec, marker_corners

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


def vsplan(*args: str) -> Result:
    """``vsplan ARGS`` in this process (typer's CliRunner: exit code, stdout and stderr apart)."""
    r = CliRunner().invoke(app, list(args))
    return Result(r.exit_code, r.stdout, r.stderr)


def vsplan_process(*args: str) -> subprocess.CompletedProcess:
    """``python -m vsplan ARGS`` in a subprocess (what a user's shell sees)."""
    return subprocess.run([sys.executable, "-m", "vsplan", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=300, check=False)  # fmt: skip


def write_opencv_intrinsics(path: Path, K: np.ndarray, size: tuple[int, int]) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", size[0])
    fs.write("image_height", size[1])
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.zeros((1, 5)))
    fs.release()
    return path


def write_ros_camera_info(path: Path, K: np.ndarray, size: tuple[int, int]) -> Path:
    k = ", ".join(f"{x:.6f}" for x in K.reshape(-1))
    path.write_text(f"image_width: {size[0]}\nimage_height: {size[1]}\ncamera_name: cam\n"
                    f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{k}]\ndistortion_model: plumb_bob\n"
                    f"distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0, 0, 0, 0, 0]\n")  # fmt: skip
    return path


def rendered_views(config: Path, out: Path) -> tuple[Path, Path, Path, np.ndarray]:
    """The scene's initial and desired images rendered by the simulator (PNG), its intrinsics (OpenCV YAML),
    and the true ``gMi``."""
    from vsplan.sim.views import make_plant
    from vsplan.stages.common import scene_from_config

    scene = scene_from_config(load_config(config))
    try:
        plant = make_plant(scene)
        paths = []
        for name, q in (("init", scene.q_init), ("goal", scene.q_goal)):
            scene.robot.set_joint_positions(q)
            paths.append(out / f"{name}.png")
            cv2.imwrite(str(paths[-1]), plant.render()[:, :, ::-1])
        cam = write_opencv_intrinsics(out / "camera.yaml", scene.intrinsics.K, scene.intrinsics.image_size)
        gMi = scene.gMi
    finally:
        scene.close()
    return paths[0], paths[1], cam, gMi


def first_pose(run: Path) -> tuple[np.ndarray, np.ndarray]:
    cam = pd.read_csv(run / "plan_camera.csv")
    row = cam.iloc[0]
    return (np.array([row.t_x_m, row.t_y_m, row.t_z_m]), np.array([row.r_x_rad, row.r_y_rad, row.r_z_rad]))


def check_tables(run: Path) -> None:
    """The CSV and Parquet tables hold the same plan as plan.mcap: one row per step, s*_0 the initial image."""
    feats = pd.read_csv(run / "plan_features.csv")
    cam = pd.read_csv(run / "plan_camera.csv")
    pd.testing.assert_frame_equal(feats, pd.read_parquet(run / "plan_features.parquet"), check_exact=False)
    pd.testing.assert_frame_equal(cam, pd.read_parquet(run / "plan_camera.parquet"), check_exact=False)
    s_star = read_mcap(run / "plan.mcap", topics=["/plan/features"]).array("/plan/features", "s_star")
    assert len(feats) == len(cam) == len(s_star)
    np.testing.assert_allclose(feats[["u0", "v0"]].to_numpy(), s_star[:, 0, :], atol=1e-9)


def test_rendered_marker_photos(tmp_path):
    """The paper's case with a marker, rendered and written to PNG: the planar plan's first camera pose is
    the true gMi: translation within 1 mm with d* = 0.4 m (measured 0.12 mm), rotation within 0.1 deg
    (measured 0.016 deg)."""
    init, goal, cam, gMi = rendered_views(ROOT / "configs" / "paper" / "fig6_planar_aruco.toml", tmp_path)
    res = vsplan("plan", "--images", str(init), str(goal), "--intrinsics", str(cam), "--target", "aruco",
                 "--d-star", "0.4", "--out", str(tmp_path / "run"), "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "planar_target" in res.stdout and "converged" in res.stdout
    check_tables(tmp_path / "run")
    t, r = first_pose(tmp_path / "run")
    assert np.abs(t - gMi[:3, 3]).max() < 1e-3
    assert np.rad2deg(np.linalg.norm(r - matrix_to_rotvec(gMi[:3, :3]))) < 0.1


def test_rendered_disk_photos_known_target(tmp_path):
    """configs/small/planned_planar.toml's disks rendered to PNG, with their model (--model): the known-target
    plan's first pose is gMi within 2 mm and 0.2 deg (measured 0.54 mm, 0.071 deg)."""
    init, goal, cam, gMi = rendered_views(ROOT / "configs" / "small" / "planned_planar.toml", tmp_path)
    model = tmp_path / "model.csv"
    np.savetxt(model, marker_corners(0.15)[:, :2], delimiter=",", header="x_m,y_m")  # the square's disks
    res = vsplan("plan", "--images", str(init), str(goal), "--intrinsics", str(cam), "--model", str(model),
                 "--out", str(tmp_path / "run"), "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "known_target" in res.stdout
    check_tables(tmp_path / "run")
    t, r = first_pose(tmp_path / "run")
    assert np.abs(t - gMi[:3, 3]).max() < 2e-3
    assert np.rad2deg(np.linalg.norm(r - matrix_to_rotvec(gMi[:3, :3]))) < 0.2


def test_photograph_like_marker(tmp_path):
    """A marker warped onto a textured, blurred, noisy background at the paper's two camera poses (no
    simulator), ROS camera_info intrinsics: the planar plan starts at gMi (translation within 5 mm, rotation
    within 0.5 deg; measured 0.83 mm, 0.16 deg)."""
    spec = MarkerSpec("DICT_APRILTAG_36h11", 11)
    K = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
    wMo, wMg, wMi = paper_camera_poses()
    paths = []
    for name, wMc, seed in (("init", wMi, 1), ("goal", wMg, 2)):
        p, _ = project_points(transform_points(inv_pose(wMc) @ wMo, marker_corners(0.15)), K)
        paths.append(tmp_path / f"{name}.jpg")
        img = photo_like(spec, marker_to_image_homography(spec, p), (640, 480), seed=seed)
        cv2.imwrite(str(paths[-1]), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    cfg = tmp_path / "target.toml"
    cfg.write_text('[target]\nkind = "aruco"\ndictionary = "DICT_APRILTAG_36h11"\nmarker_id = 11\n')
    cam = write_ros_camera_info(tmp_path / "camera_info.yaml", K, (640, 480))
    res = vsplan("plan", "--images", str(paths[0]), str(paths[1]), "--intrinsics", str(cam), "--config", str(cfg),
                 "--d-star", "0.4", "--out", str(tmp_path / "run"), "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    gMi = inv_pose(wMg) @ wMi
    t, r = first_pose(tmp_path / "run")
    assert np.abs(t - gMi[:3, 3]).max() < 5e-3
    assert np.rad2deg(np.linalg.norm(r - matrix_to_rotvec(gMi[:3, :3]))) < 0.5


@pytest.fixture(scope="module")
def marker_photos(tmp_path_factory) -> tuple[Path, Path, Path]:
    d = tmp_path_factory.mktemp("photos")
    init, goal, cam, _ = rendered_views(ROOT / "configs" / "paper" / "fig6_planar_aruco.toml", d)
    return init, goal, cam


@pytest.mark.parametrize("content, cause", [
    (None, "intrinsics file not found"),
    ("camera_name: cam\nimage_width: 640\n", "no camera_matrix"),
    ("camera_matrix: {rows: 3, cols: 3, data: [1, 2, 3]}\n", "not an intrinsics file"),
    ("camera_matrix: [unclosed\n", "not an intrinsics file"),
    ("camera_matrix:\n  rows: 3\n  cols: 3\n  data: [800, 0, 320, 0, -800, 240, 0, 0, 1]\n", "not an intrinsics file"),
])  # fmt: skip
def test_wrong_intrinsics_file(tmp_path, marker_photos, content, cause):
    """A one-line error naming the intrinsics file, exit code 2, nothing written."""
    init, goal, _ = marker_photos
    bad = tmp_path / "bad.yaml"
    if content is not None:
        bad.write_text(content)
    out = tmp_path / "run"
    run = vsplan_process if content is None else vsplan  # once through the shell's process
    res = run("plan", "--images", str(init), str(goal), "--intrinsics", str(bad), "--target", "aruco",
              "--out", str(out))  # fmt: skip
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and cause in lines[0], res.stderr
    assert not out.exists()


def test_image_without_target(tmp_path, marker_photos):
    """An image with no marker (or no disks; or not an image): a one-line error naming it, exit 2, nothing
    written; an existing output is kept."""
    init, goal, cam = marker_photos
    empty = tmp_path / "empty.png"
    cv2.imwrite(str(empty), np.full((480, 640), 90, np.uint8))
    notimg = tmp_path / "notes.png"
    notimg.write_text("not an image")
    out = tmp_path / "run"
    for args, named, cause in (
        (["--images", str(init), str(empty), "--target", "aruco"], empty, "marker 0 of DICT_4X4_50 not detected"),
        (["--images", str(empty), str(empty)], empty, "white disks found"),
        (["--images", str(notimg), str(goal), "--target", "aruco"], notimg, "not an image file"),
    ):
        res = vsplan("plan", *args, "--intrinsics", str(cam), "--out", str(out))
        assert res.returncode == 2, res.stderr
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and cause in lines[0] and str(named) in lines[0], res.stderr
        assert not out.exists()
    ok = vsplan("plan", "--images", str(init), str(goal), "--intrinsics", str(cam), "--target", "aruco",
                "--out", str(out), "-q")  # fmt: skip
    assert ok.returncode == 0, ok.stderr
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    res = vsplan("plan", "--images", str(init), str(empty), "--intrinsics", str(cam), "--target", "aruco",
                 "--out", str(out), "--force")  # fmt: skip
    assert res.returncode == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
