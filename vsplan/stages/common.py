"""What the pipeline stages share: run directories, seeds, the scene built from a config, input errors.

Each stage is a plain function ``(config, run directory, ...) -> result`` that reads only the previous
stages' MCAP files and its config, and writes one MCAP file (and, for ``analyze``, tables and figures).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from vsplan._types import Array
from vsplan.config import ExperimentConfig
from vsplan.errors import OutputExistsError, SceneConfigError, StageInputError
from vsplan.geometry import check_rigid, make_pose, rotvec_to_matrix
from vsplan.logging import LogError, require_stage

STAGES = ("calibrate", "plan", "servo", "analyze")
STAGE_FILES = {
    "calibrate": "calibrate.mcap",
    "plan": "plan.mcap",
    "servo": "servo.mcap",
    "analyze": "analyze/analyze.mcap",
}


def _scene_fields(cfg: ExperimentConfig, exc: BaseException) -> str:
    """The config fields an error of the scene points at."""
    from vsplan.errors import InvalidTargetError

    if isinstance(exc, InvalidTargetError) and cfg.target.kind == "aruco":
        return "scene.target_side_m / target"
    if isinstance(exc, InvalidTargetError):
        return "scene.marks_m" if cfg.scene.marks_m is not None else "scene.target_side_m / scene.disk_radius_m"
    text = str(exc)
    if text.startswith("initial"):
        return "scene.displacement_t_mm / scene.displacement_thetau_deg"
    if text.startswith("desired"):
        return "scene.goal_distance_m / scene.target_tilt_deg / scene.hand_eye"
    return "scene"


@contextmanager
def scene_errors(cfg: ExperimentConfig) -> Iterator[None]:
    """Re-raise the simulator's refusals of the configured scene as :class:`SceneConfigError` naming fields.

    Converted: :class:`~vsplan.errors.InvalidTargetError` (collinear or overlapping marks),
    :class:`~vsplan.errors.UnreachablePoseError`, :class:`~vsplan.errors.PointBehindCameraError`,
    :class:`~vsplan.errors.PointOutsideImageError` and
    :class:`~vsplan.errors.TargetNotVisibleError` (a mark behind, outside or not detected in the
    initial or desired image).
    """
    from vsplan.errors import (
        InvalidTargetError,
        PointBehindCameraError,
        PointOutsideImageError,
        TargetNotVisibleError,
        UnreachablePoseError,
    )

    kinds = (InvalidTargetError, UnreachablePoseError, PointBehindCameraError, PointOutsideImageError,
             TargetNotVisibleError)  # fmt: skip
    try:
        yield
    except kinds as exc:
        raise SceneConfigError(f"{_scene_fields(cfg, exc)}: {exc}") from None


def stage_seed(cfg: ExperimentConfig, stage: str) -> np.random.SeedSequence:
    """The stage's own seed: ``SeedSequence(cfg.seed)`` spawned once per stage, in :data:`STAGES` order."""
    children = np.random.SeedSequence(cfg.seed).spawn(len(STAGES))
    return children[STAGES.index(stage)]


def stage_path(run_dir: Path, stage: str) -> Path:
    """Path of a stage's MCAP file in ``run_dir``."""
    return Path(run_dir) / STAGE_FILES[stage]


def prepare_output(run_dir: Path, stage: str, force: bool) -> Path:
    """The stage's output path, checked not to exist unless ``force``.

    Creates nothing: the directory is made when the first output is written (the log writer does it), so
    a stage refused later for a bad input leaves no trace.

    Raises
    ------
    OutputExistsError
        If the output already exists and ``force`` is false (nothing is touched).
    """
    out = stage_path(run_dir, stage)
    if out.exists() and not force:
        raise OutputExistsError(f"{out}: already exists (use --force to overwrite it)")
    return out


def input_log(run_dir: Path, stage: str) -> Path:
    """Path of a previous stage's log, checked to exist, be a finished MCAP, and come from ``stage``.

    Raises
    ------
    StageInputError
        Missing, unfinished (``.partial`` only), damaged, or written by another stage.
    """
    path = stage_path(run_dir, stage)
    if not path.exists():
        partial = path.with_name(path.name + ".partial")
        hint = f" (only {partial.name} exists: that run did not finish)" if partial.exists() else ""
        raise StageInputError(f"{path}: missing input from the '{stage}' stage{hint}; run `vsplan {stage}` first")
    try:
        require_stage(path, stage)
    except LogError as err:
        raise StageInputError(str(err)) from None
    return path


def hand_eye_from_config(cfg: ExperimentConfig) -> Array:
    """``eMc`` (4, 4) from ``scene.hand_eye``; checked rigid (``NotRigidError`` names ``scene.hand_eye``)."""
    he = cfg.scene.hand_eye
    if he.matrix is not None:
        return check_rigid(np.asarray(he.matrix, dtype=float), "scene.hand_eye.matrix")
    r, p, y = np.deg2rad(he.rpy_deg)
    R = rotvec_to_matrix([0, 0, y]) @ rotvec_to_matrix([0, p, 0]) @ rotvec_to_matrix([r, 0, 0])
    return make_pose(R, he.translation_m)


def scene_from_config(cfg: ExperimentConfig):
    """The simulated scene of the experiment (PyBullet; the robot is left at the goal pose).

    Returns
    -------
    vsplan.sim.scene.PaperScene
    """
    from vsplan.sim.scene import build_paper_scene
    from vsplan.vision.fiducials import MarkerSpec

    sc, cam = cfg.scene, cfg.camera
    u0, v0 = cam.principal_point
    fx, fy = cam.focal_px
    marks = None if sc.marks_m is None else np.column_stack((np.asarray(sc.marks_m), np.zeros(len(sc.marks_m))))
    with scene_errors(cfg):
        scene = build_paper_scene(
            width=cam.width,
            height=cam.height,
            fx=fx,
            fy=fy,
            u0=u0,
            v0=v0,
            target_side=sc.target_side_m,
            disk_radius=sc.disk_radius_m,
            goal_distance=sc.goal_distance_m,
            marks=marks,
            target_tilt_deg=sc.target_tilt_deg,
            translation=np.asarray(sc.displacement_t_mm) / 1000.0,
            thetau_deg=sc.displacement_thetau_deg,
            robot=sc.robot,
            eMc=hand_eye_from_config(cfg),
            actuation=cfg.actuation,
            robot_base=None if sc.robot_base_m is None else make_pose(np.eye(3), sc.robot_base_m),
            marker=MarkerSpec.from_config(cfg.target),
        )
    if sc.occluders:
        from vsplan.sim.occluder import SceneOccluders

        SceneOccluders(scene.world, occluder_specs(cfg), scene.wMo)
    return scene


def occluder_specs(cfg: ExperimentConfig) -> list:
    """The scene's occluders (:class:`vsplan.sim.occluder.OccluderSpec`) from ``[[scene.occluders]]``."""
    from vsplan.sim.occluder import OccluderSpec

    return [OccluderSpec.from_position_rpy(o.size_m, o.position_m, o.rpy_deg) for o in cfg.scene.occluders]


def flat(M: Array) -> list[float]:
    """Row-major list of an array (for records)."""
    return np.asarray(M, dtype=float).reshape(-1).tolist()
