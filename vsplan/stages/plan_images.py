"""Plan from two photographs: ``vsplan plan --images INIT GOAL --intrinsics FILE [--model FILE]``.

The planar planner needs only the two images and an estimate of ``K`` (sec. 3); the known-target planner
the target's model too (sec. 2). This stage reads the two image files (PNG, JPEG: anything ``cv2.imread``
reads), the intrinsics from an OpenCV calibration file (``cv2.FileStorage`` YAML / XML with ``camera_matrix``
and ``distortion_coefficients``) or a ROS ``camera_info`` YAML, undistorts both images, measures the features
(a fiducial marker's corners by id, :mod:`vsplan.vision.fiducials`; or white disks,
:func:`vsplan.vision.blobs.detect_blobs`), plans, and writes ``plan.mcap`` (:mod:`vsplan.stages.plan_record`)
and the planned image trajectories and camera path as ``plan_features.csv`` / ``plan_camera.csv`` and their
Parquet twins, which a robot program can read.

Disks carry no identity: the desired image's disks are taken clockwise from the one nearest the image's
top-left corner, and the initial image's in the cyclic order of least total image motion (a square of disks
is symmetric: under a rotation about the optical axis above 45 deg this is not the user's correspondence;
a marker's ids have no such ambiguity). A ``--model``'s points are listed in the desired image's order.

Every refusal (unreadable image or intrinsics file, a target not found) is a
:class:`~vsplan.errors.StageInputError` naming the file, raised before anything is written.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import yaml

from vsplan._types import Array
from vsplan.camera import validate_K
from vsplan.config import PlannerConfig, TargetConfig
from vsplan.errors import InvalidInputError, StageInputError
from vsplan.geometry import matrix_to_rotvec
from vsplan.logging import McapLogWriter
from vsplan.methods import Knowledge
from vsplan.methods import plan as plan_method
from vsplan.planning import PlanResult
from vsplan.stages.plan_record import PlanInputs, write_plan
from vsplan.vision.blobs import BlobDetectorConfig, detect_blobs
from vsplan.vision.fiducials import MarkerDetector, MarkerSpec

#: The files written besides ``plan.mcap``.
OUTPUT_FILES = ("plan.mcap", "plan_features.csv", "plan_features.parquet", "plan_camera.csv", "plan_camera.parquet")


@dataclass(frozen=True)
class CameraFile:
    """Intrinsics read from a calibration file: ``K`` (3, 3) px, distortion (k,), image size (W, H) or None."""

    K: Array
    dist: Array
    image_size: tuple[int, int] | None


def read_intrinsics(path: Path) -> CameraFile:
    """``camera_matrix`` / ``distortion_coefficients`` of an OpenCV (``cv2.FileStorage``) or ROS ``camera_info`` file.

    Raises
    ------
    StageInputError
        Missing or unreadable file, no ``camera_matrix``, or not a valid intrinsic matrix; names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise StageInputError(f"{path}: intrinsics file not found")
    try:
        cam = _read_ros(path) if path.suffix.lower() in (".yaml", ".yml") else None
        if cam is None:
            cam = _read_filestorage(path)
        K = validate_K(cam.K)
    except StageInputError:
        raise
    except (InvalidInputError, cv2.error, yaml.YAMLError, ValueError, TypeError, KeyError, UnicodeDecodeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise StageInputError(f"{path}: not an intrinsics file: {first}") from None
    return CameraFile(K, cam.dist, cam.image_size)


def _read_ros(path: Path) -> CameraFile | None:
    """A ROS ``camera_info`` YAML (``camera_matrix: {rows, cols, data}``), or None for another YAML."""
    text = path.read_text()
    if text.lstrip().startswith("%YAML"):
        return None  # cv2.FileStorage's own YAML
    data = yaml.safe_load(text)
    if not isinstance(data, dict) or "camera_matrix" not in data:
        raise StageInputError(f"{path}: no camera_matrix (an OpenCV or ROS camera_info calibration file)")
    K = np.asarray(data["camera_matrix"]["data"], dtype=float).reshape(3, 3)
    dist = np.asarray((data.get("distortion_coefficients") or {}).get("data", []), dtype=float).reshape(-1)
    size = (int(data["image_width"]), int(data["image_height"])) if "image_width" in data else None
    return CameraFile(K, dist, size)


def _read_filestorage(path: Path) -> CameraFile:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise StageInputError(f"{path}: not an OpenCV calibration file (cv2.FileStorage cannot read it)")
        node = fs.getNode("camera_matrix")
        K = None if node.empty() else node.mat()
        if K is None:
            raise StageInputError(f"{path}: no camera_matrix (an OpenCV or ROS camera_info calibration file)")
        dnode = fs.getNode("distortion_coefficients")
        d = None if dnode.empty() else dnode.mat()
        w, h = fs.getNode("image_width"), fs.getNode("image_height")
        size = None if w.empty() or h.empty() else (int(w.real()), int(h.real()))
    finally:
        fs.release()
    return CameraFile(np.asarray(K, dtype=float), np.zeros(0) if d is None else np.asarray(d, float).reshape(-1), size)


def read_image(path: Path, cam: CameraFile) -> np.ndarray:
    """The image at ``path`` as grey uint8, undistorted with ``cam`` (its size checked against the file's).

    Raises
    ------
    StageInputError
        Missing or unreadable image, or a size other than the calibration's; names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise StageInputError(f"{path}: image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise StageInputError(f"{path}: not an image file (PNG, JPEG, ... that cv2.imread reads)")
    if cam.image_size is not None and (img.shape[1], img.shape[0]) != cam.image_size:
        raise StageInputError(f"{path}: the image is {img.shape[1]}x{img.shape[0]}, the intrinsics file's camera "
                              f"{cam.image_size[0]}x{cam.image_size[1]}")  # fmt: skip
    if cam.dist.size and np.any(cam.dist != 0):
        img = cv2.undistort(img, cam.K, cam.dist)
    return img


def disk_features(image: np.ndarray, n: int, where: Path, reference: Array | None = None) -> Array:
    """The ``n`` brightest-blob centroids (n, 2) px: clockwise from the one nearest the top-left, or (with a
    ``reference``) in the cyclic shift of that order with the least total motion from ``reference``.

    Raises
    ------
    StageInputError
        Fewer than ``n`` blobs (names the file).
    """
    blobs = [b for b in detect_blobs(image, BlobDetectorConfig()) if not b.touches_border]
    if len(blobs) < n:
        raise StageInputError(f"{where}: {len(blobs)} white disks found away from the border, {n} needed")
    blobs = sorted(blobs, key=lambda b: -b.size)[:n]
    c = np.array([b.centroid for b in blobs])
    m = c.mean(axis=0)
    c = c[np.argsort(np.arctan2(c[:, 1] - m[1], c[:, 0] - m[0]))]  # clockwise on screen (v down)
    if reference is None:
        return np.roll(c, -int(np.argmin(c.sum(axis=1))), axis=0)
    costs = [float(np.linalg.norm(np.roll(c, -k, axis=0) - reference, axis=1).sum()) for k in range(n)]
    return np.roll(c, -int(np.argmin(costs)), axis=0)


def image_features(
    images: tuple[np.ndarray, np.ndarray], paths: tuple[Path, Path], target: TargetConfig, n: int
) -> tuple[Array, Array]:
    """``(s_init, s_goal)`` (n, 2) px measured in the (undistorted) initial and desired images."""
    marker = MarkerSpec.from_config(target)
    if marker is not None:
        det = MarkerDetector(marker)
        out = []
        for img, path in zip(images, paths, strict=True):
            try:
                out.append(det.detect(img))
            except InvalidInputError as exc:
                raise StageInputError(f"{path}: {exc}") from None
        return out[0], out[1]
    s_goal = disk_features(images[1], n, paths[1])
    return disk_features(images[0], n, paths[0], reference=s_goal), s_goal


def read_model(path: Path | None) -> Array | None:
    """The target's points (N, 3) m from a CSV / whitespace text file of ``x y [z]`` rows, or None."""
    if path is None:
        return None
    path = Path(path)
    if not path.is_file():
        raise StageInputError(f"{path}: model file not found")
    try:
        P = np.loadtxt(path, delimiter="," if path.read_text().count(",") else None, ndmin=2, comments="#")
    except ValueError as exc:
        raise StageInputError(f"{path}: not a table of x, y[, z] rows (m): {exc}") from None
    if P.ndim != 2 or P.shape[1] not in (2, 3) or len(P) < 4 or not np.all(np.isfinite(P)):
        raise StageInputError(f"{path}: expected >= 4 rows of x, y[, z] (m), got shape {P.shape}")
    return np.column_stack([P, np.zeros(len(P))]) if P.shape[1] == 2 else P


def plan_tables(plan: PlanResult, d_star_hat: float) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The planned image trajectories (one row per step: ``u_j``, ``v_j`` px) and camera path (``gMk``: the
    camera at step ``k`` in the desired camera frame, ``t_x/y/z`` m, rotation vector ``r_x/y/z`` rad)."""
    F = plan.features
    feats = pd.DataFrame({"step": np.arange(len(F))})
    for j in range(F.shape[1]):
        feats[f"u{j}"], feats[f"v{j}"] = F[:, j, 0], F[:, j, 1]
    rv = np.array([matrix_to_rotvec(M[:3, :3]) for M in plan.gMk])
    t = plan.gMk[:, :3, 3]
    cam = pd.DataFrame({"step": np.arange(len(t)), "t_x_m": t[:, 0], "t_y_m": t[:, 1], "t_z_m": t[:, 2],
                        "r_x_rad": rv[:, 0], "r_y_rad": rv[:, 1], "r_z_rad": rv[:, 2]})  # fmt: skip
    cam.attrs["d_star_hat_m"] = d_star_hat
    return feats, cam


def plan_from_images(
    init: Path, goal: Path, intrinsics: Path, out: Path, *, target: TargetConfig | None = None,
    model: Path | None = None, d_star_m: float | None = None, planner: PlannerConfig | None = None,
    force: bool = False,
) -> PlanInputs:  # fmt: skip
    """Read, measure and plan (see the module docstring); write the outputs in ``out`` only when all succeeded.

    ``d_star_m``: the distance of the target plane to the desired camera (m) that scales a planar plan's
    translations (default 1: the camera path in units of ``d*``); a known-target plan's are metric.

    Raises
    ------
    StageInputError
        Unreadable or inconsistent input (the file is named), or an output already there without ``force``.
    """
    target = target if target is not None else TargetConfig()
    existing = [out / f for f in OUTPUT_FILES if (out / f).exists()]
    if existing and not force:
        raise StageInputError(f"{existing[0]}: already exists (use --force to overwrite it)")
    cam = read_intrinsics(intrinsics)
    oP = read_model(model)
    images = (read_image(init, cam), read_image(goal, cam))
    if images[0].shape != images[1].shape:
        raise StageInputError(f"{goal}: {images[1].shape[1]}x{images[1].shape[0]} px, {init} is "
                              f"{images[0].shape[1]}x{images[0].shape[0]} px")  # fmt: skip
    n = 4 if oP is None else len(oP)
    if target.kind == "aruco" and n != 4:
        raise StageInputError(f"{model}: a marker's model is its 4 corners, got {n} points")
    s_init, s_goal = image_features(images, (init, goal), target, n)
    size = (int(images[0].shape[1]), int(images[0].shape[0]))
    d = 1.0 if d_star_m is None else float(d_star_m)
    if not (math.isfinite(d) and d > 0):
        raise StageInputError(f"--d-star: must be a distance > 0 m, got {d_star_m}")
    method = "known_target" if oP is not None else "planar_target"
    model_points = oP if oP is not None else np.full((n, 3), np.nan)
    pc = planner if planner is not None else PlannerConfig()
    t0 = time.perf_counter()
    kn = Knowledge(cam.K, d, model_points, size)
    plan = plan_method("planned_known" if oP is not None else "planned_planar", kn, s_init, s_goal, pc)
    planning_time = time.perf_counter() - t0
    inputs = PlanInputs(method, s_init, s_goal, model_points, plan, 1.0)
    _write(out, inputs, cam.K, size, d, pc, planning_time, force)
    return inputs


def _write(
    out: Path,
    inputs: PlanInputs,
    K: Array,
    size: tuple[int, int],
    d: float,
    pc: PlannerConfig,
    planning_time: float,
    force: bool,
) -> None:
    """``plan.mcap`` and the CSV / Parquet tables in ``out`` (created)."""
    out.mkdir(parents=True, exist_ok=True)
    assert inputs.plan is not None
    with McapLogWriter(out / "plan.mcap", stage="plan", config={"images": True}, seed=0, overwrite=force) as log:
        write_plan(log, inputs, K_used=K, image_size=size, d_star_hat=d, alpha_px=pc.alpha(size[0]),
                   repulsion=pc.repulsion, planning_time_s=planning_time, wMc_goal=np.eye(4))  # fmt: skip
    if inputs.plan.converged:
        feats, cam = plan_tables(inputs.plan, d)
        feats.to_csv(out / "plan_features.csv", index=False)
        feats.to_parquet(out / "plan_features.parquet", index=False)
        cam.to_csv(out / "plan_camera.csv", index=False)
        cam.to_parquet(out / "plan_camera.parquet", index=False)


__all__ = [
    "CameraFile",
    "OUTPUT_FILES",
    "disk_features",
    "plan_from_images",
    "plan_tables",
    "read_image",
    "read_intrinsics",
    "read_model",
]
