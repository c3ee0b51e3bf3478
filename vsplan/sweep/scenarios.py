"""Scenario drawing for the sweeps: one seeded, order-independent scenario per trial index.

Trial ``i`` draws from generators seeded with ``numpy.random.SeedSequence(seed, spawn_key=(i, stream))``
(the ``i``-th child of the sweep's seed sequence, then one grandchild per stream), so its scenario
depends only on the seed, the index and the distributions -- not on how many trials ran before, nor in
which order, nor on which worker. Separate streams for the geometry, the calibration errors and the
measurement noise keep one from shifting another: the same seed gives the same geometry with or without
calibration errors.

Geometry is drawn by rejection: a draw is accepted only if every mark is in front of both cameras (depth
``>= acceptance.min_depth_m``) and inside both the desired and the initial image with a margin of
``acceptance.margin_px`` *outside its disk* (the centre at least ``margin + f r / Z`` px from every border,
``r = target.disk_radius_mm``), in both modes, so that projection and rendered sweeps of one seed share
their scenarios and a rendered disk never starts on the border. The number of draws is kept
(``Scenario.draws``) so the report can give the rejection rate.

A draw is also rejected when a camera is behind the target plane: the marks are one-sided disks facing the
target's ``z_o < 0`` half-space (:mod:`vsplan.sim.target`), so both camera centres must lie there; and, in
rendered mode, when a disk is seen edge-on (``edge_on``): its image's minor axis (:func:`min_disk_axis_px`)
is below ``acceptance.min_disk_axis_px`` in one of the views. (Projection mode measures exact points at any
angle and keeps those scenes: a rendered sweep shares a seed's scenes with the projection sweep except the
ones it cannot measure.) The target's tilt is drawn relative to the *goal*
camera; the initial camera, rotated by the displacement, can see the same plate edge-on (a line of sight
nearly in the plate's plane: a sub-pixel minor axis, no blob detected).

Scenario files (``[scenarios] file = "PATH"``, CSV or Parquet, :func:`read_scenario_file`) replace the
draw: row ``i`` is trial ``i``'s target pose ``gMo`` (``target_rotvec_*`` rad, ``target_t_*`` m, in the
goal camera frame), ``side_m`` (the square's marks at ``(+/-side/2, +/-side/2, 0)``) and optionally the
initial camera pose ``gMi`` (``initial_rotvec_*``, ``initial_t_*``; otherwise drawn from
``[displacement]``). Calibration errors and noise are drawn as for a drawn trial (same streams), so a
drawn sweep written as a file (:func:`write_scenario_file`) and replayed gives the same rows. A row that
fails the acceptance is not redrawn: its scenario carries the reason (``Scenario.invalid``) and every
method's outcome is ``invalid_scenario``.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from vsplan._types import Array
from vsplan.camera import Intrinsics, image_margin
from vsplan.errors import ScenarioDrawError, ScenarioFileError
from vsplan.estimates import estimated_intrinsics, hand_eye_error, intrinsics_factors, random_unit_vector
from vsplan.geometry import inv_pose, make_pose, matrix_to_rotvec, rotvec_to_matrix, transform_points
from vsplan.sweep.sweep_config import SweepConfig
from vsplan.vision.disk_projection import disk_image_semi_axes
from vsplan.vision.fiducials import MarkerSpec

#: Stream numbers of a trial's seed sequence (``spawn_key = (trial, stream)``).
STREAM_GEOMETRY = 0
STREAM_CALIBRATION = 1
STREAM_NOISE = 2
STREAM_VIEWS = 3
STREAM_FAULTS = 4

#: Why a geometry draw was rejected (keys of ``Scenario.rejections``): mark spacing, a mark not inside the
#: desired / initial image, a camera behind the target plane (the marks face one side only), a disk seen so
#: nearly edge-on that its image is thinner than ``acceptance.min_disk_axis_px`` in one of the views.
REJECTION_REASONS = ("marks", "desired_view", "initial_view", "behind_plane", "edge_on")

#: Required columns of a scenario file (SI units): ``gMo`` as a rotation vector (rad) and a translation (m),
#: and the square's side (m).
TARGET_COLUMNS = ("target_rotvec_x", "target_rotvec_y", "target_rotvec_z", "target_t_x", "target_t_y", "target_t_z")
SIDE_COLUMN = "side_m"
#: Optional columns: ``gMi`` (all six or none); without them the displacement is drawn from ``[displacement]``.
INITIAL_COLUMNS = (
    "initial_rotvec_x", "initial_rotvec_y", "initial_rotvec_z", "initial_t_x", "initial_t_y", "initial_t_z",
)  # fmt: skip


def trial_generator(seed: int, trial: int, stream: int) -> np.random.Generator:
    """The generator of ``stream`` for trial ``trial`` of a sweep seeded with ``seed``.

    ``SeedSequence(seed, spawn_key=(trial, stream))`` is what ``SeedSequence(seed).spawn(trial + 1)[trial]
    .spawn(stream + 1)[stream]`` gives, computed directly (no other trial's sequence is made).
    """
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(trial), int(stream))))


def true_intrinsics(cfg: SweepConfig) -> Intrinsics:
    """The simulated camera of the sweep (:meth:`vsplan.config.CameraConfig.intrinsics`)."""
    return cfg.camera.intrinsics()


@dataclass(frozen=True, eq=False)
class Scenario:
    """One trial's world and what the controllers are told about it.

    Geometry (true): the world is the goal camera frame (goal pose = identity).

    Attributes
    ----------
    trial : int
    intrinsics : Intrinsics
        True camera.
    model_points : ndarray, shape (N, 3)
        Mark centres ``oP`` in the target frame (m), the square's corners first.
    gMo, gMi : ndarray, shape (4, 4)
        Target and initial camera in the goal camera frame.
    s_goal, s_init : ndarray, shape (N, 2)
        Exact projections (px) in the desired and initial images.
    rotation_deg, axis, translation_mm, direction
        The displacement: ``gMi = [exp(rotation * axis) | -translation * direction]``.
    side_mm, tilt_deg, yaw_deg, offset_mm, distance_m, n_marks
        The target draw.
    K_hat : ndarray, shape (3, 3)
        Estimated intrinsics given to planners and controllers.
    intrinsics_error : float
        The drawn relative error level ``e`` (see :class:`~vsplan.sweep.sweep_config.CalibrateSpec`).
    d_star, d_star_hat : float
        True distance of the target plane to the goal camera (m), and its estimate.
    d_star_error : float
    cMc_hat : ndarray, shape (4, 4)
        Hand-eye error ``eMc^-1 eMc-hat`` (identity when there is none).
    hand_eye_translation_mm, hand_eye_rotation_deg : float
    noise_px : float
        Pixel noise standard deviation.
    draws : int
        Geometry draws made for this trial (1 = the first draw was accepted; 1 for a scenario-file row).
    rejections : dict of str to int
        Rejected draws by reason (:data:`REJECTION_REASONS`).
    invalid : str
        Why a scenario-file row fails the acceptance; ``""`` if valid.
    """

    trial: int
    intrinsics: Intrinsics
    model_points: Array
    gMo: Array
    gMi: Array
    s_goal: Array
    s_init: Array
    rotation_deg: float
    axis: Array
    translation_mm: float
    direction: Array
    side_mm: float
    tilt_deg: float
    yaw_deg: float
    offset_mm: float
    distance_m: float
    n_marks: int
    K_hat: Array
    intrinsics_error: float
    d_star: float
    d_star_hat: float
    d_star_error: float
    cMc_hat: Array
    hand_eye_translation_mm: float
    hand_eye_rotation_deg: float
    noise_px: float
    draws: int
    rejections: dict[str, int] = field(default_factory=dict)
    #: Why a scenario-file row fails the acceptance (a :data:`REJECTION_REASONS` entry and the numbers);
    #: ``""`` for a valid scenario. Drawn scenarios are always valid.
    invalid: str = ""
    #: The rotation vectors (rad, shape (3,)) ``gMo`` and ``gMi`` were built from (what a scenario file holds).
    target_rotvec: Array | None = None
    initial_rotvec: Array | None = None

    @property
    def true_goal_depths(self) -> Array:
        """True depths ``Z*`` (m) of the marks in the goal camera, shape (N,)."""
        return transform_points(self.gMo, self.model_points)[:, 2]

    def margins(self) -> tuple[float, float]:
        """Smallest distance (px) of a mark to the image border in the initial and the desired image."""
        size = self.intrinsics.image_size
        return float(image_margin(self.s_init, size).min()), float(image_margin(self.s_goal, size).min())

    def params(self) -> dict[str, Any]:
        """The scenario's scalar parameters, for a results row (units in the names)."""
        m_init, m_goal = self.margins()
        return {
            "trial": self.trial,
            "rotation_deg": self.rotation_deg,
            "axis_x": float(self.axis[0]),
            "axis_y": float(self.axis[1]),
            "axis_z": float(self.axis[2]),
            "translation_mm": self.translation_mm,
            "direction_x": float(self.direction[0]),
            "direction_y": float(self.direction[1]),
            "direction_z": float(self.direction[2]),
            "side_mm": self.side_mm,
            "tilt_deg": self.tilt_deg,
            "yaw_deg": self.yaw_deg,
            "offset_mm": self.offset_mm,
            "distance_m": self.distance_m,
            "n_marks": self.n_marks,
            "intrinsics_error": self.intrinsics_error,
            "d_star_error": self.d_star_error,
            "hand_eye_translation_mm": self.hand_eye_translation_mm,
            "hand_eye_rotation_deg": self.hand_eye_rotation_deg,
            "noise_px": self.noise_px,
            "init_margin_px": m_init,
            "goal_margin_px": m_goal,
            "draws": self.draws,
            **{f"rejected_{k}": int(self.rejections.get(k, 0)) for k in REJECTION_REASONS},
        }


def _rotation_about(axis: Array, angle_rad: float) -> Array:
    return rotvec_to_matrix(np.asarray(axis, dtype=float) * angle_rad)


def _marks(cfg: SweepConfig, rng: np.random.Generator, side: float, n_extra: int) -> Array | None:
    """Square corners (order of :func:`vsplan.cases.square_target`) + ``n_extra`` random inner marks."""
    h = 0.5 * side
    pts = [(-h, -h), (h, -h), (h, h), (-h, h)]
    sep = cfg.target.separation_m
    if side <= sep:
        return None
    for _ in range(n_extra):
        for _attempt in range(200):
            p = rng.uniform(-h, h, size=2)
            if min(np.hypot(p[0] - q[0], p[1] - q[1]) for q in pts) >= sep:
                pts.append((float(p[0]), float(p[1])))
                break
        else:
            return None
    P = np.zeros((len(pts), 3))
    P[:, :2] = pts
    return P


def _project(cMo: Array, oP: Array, K: Array) -> tuple[Array, Array]:
    cP = transform_points(cMo, oP)
    Z = cP[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.column_stack((K[0, 0] * cP[:, 0] / Z + K[0, 2], K[1, 1] * cP[:, 1] / Z + K[1, 2]))
    return p, Z


def _visible(p: Array, Z: Array, size: tuple[int, int], margin: float, radius_px_m: float, min_depth: float) -> bool:
    """Every mark in front (``Z >= min_depth``) and its disk at least ``margin`` px inside the image.

    The disk's image radius is ``radius_px_m / Z`` (``f * disk radius``, px m); the centre must then be
    ``margin + radius_px_m / Z_j`` px from every border.
    """
    if np.any(Z < min_depth) or not np.all(np.isfinite(p)):
        return False
    need = margin + radius_px_m / Z
    return bool(np.all(image_margin(p, size) >= need))


def _draw_displacement(cfg: SweepConfig, rng: np.random.Generator) -> dict[str, Any]:
    """The initial camera pose ``gMi = [exp(angle axis) | -t]`` from ``[displacement]``."""
    dp = cfg.displacement
    fixed_tu = dp.fixed_thetau_deg
    if fixed_tu is not None:
        tu = np.deg2rad(np.asarray(fixed_tu, dtype=float))
        angle = float(np.linalg.norm(tu))
        axis = tu / angle if angle > 0 else np.array([0.0, 0.0, 1.0])
    else:
        axis = random_unit_vector(rng) if dp.axis == "random" else np.asarray(dp.axis, float) / np.linalg.norm(dp.axis)
        angle = float(np.deg2rad(dp.rotation_deg.sample(rng)))
    fixed_t = dp.fixed_t_mm
    if fixed_t is not None:
        t = 1e-3 * np.asarray(fixed_t, dtype=float)
        norm = float(np.linalg.norm(t))
        direction = t / norm if norm > 0 else np.zeros(3)
    else:
        if dp.direction == "random":
            direction = random_unit_vector(rng)
        else:
            direction = np.asarray(dp.direction, float) / np.linalg.norm(dp.direction)
        norm = 1e-3 * dp.translation_mm.sample(rng)
        t = norm * direction
    rotvec = np.asarray(axis, dtype=float) * angle  # exactly what _rotation_about(axis, angle) exponentiates
    return {"gMi": make_pose(rotvec_to_matrix(rotvec), -t), "initial_rotvec": rotvec,
            "rotation_deg": float(np.rad2deg(angle)), "axis": axis, "translation_mm": 1e3 * norm,
            "direction": direction}  # fmt: skip


def _draw_geometry(cfg: SweepConfig, rng: np.random.Generator) -> dict[str, Any] | str:
    """One geometry draw; a dict, or the rejection reason."""
    tg = cfg.target
    side = 1e-3 * tg.side_mm.sample(rng)
    tilt = tg.tilt_deg.sample(rng)
    tilt_axis_angle = rng.uniform(0.0, 2.0 * np.pi)
    yaw = tg.yaw_deg.sample(rng)
    offset = 1e-3 * tg.offset_mm.sample(rng)
    offset_angle = rng.uniform(0.0, 2.0 * np.pi)
    distance = tg.distance_m.sample(rng)
    n_extra = tg.extra_marks.sample(rng)
    disp = _draw_displacement(cfg, rng)
    oP = _marks(cfg, rng, side, n_extra)
    if oP is None:
        return "marks"
    tilt_axis = np.array([np.cos(tilt_axis_angle), np.sin(tilt_axis_angle), 0.0])
    gRo = _rotation_about(tilt_axis, np.deg2rad(tilt)) @ _rotation_about(np.array([0.0, 0.0, 1.0]), np.deg2rad(yaw))
    # gMo is built from its rotation vector (a change of ~1e-16 from the product above), so that a scenario
    # file, which holds that vector, rebuilds the very same matrix (write_scenario_file, exact replays).
    target_rotvec = matrix_to_rotvec(gRo)
    gMo = make_pose(rotvec_to_matrix(target_rotvec), [offset * np.cos(offset_angle), offset * np.sin(offset_angle),
                                                      distance])  # fmt: skip
    return {
        "oP": oP, "gMo": gMo, "target_rotvec": target_rotvec, **disp, "side_mm": 1e3 * side, "tilt_deg": tilt,
        "yaw_deg": yaw, "offset_mm": 1e3 * offset, "distance_m": distance,
    }  # fmt: skip


def camera_plane_side(gMo: Array, gMc: Array) -> float:
    """Signed distance (m) of a camera centre to the target plane, positive on the marks' side.

    The marks face the target's ``z_o < 0`` half-space (:mod:`vsplan.sim.target`), so this is
    ``-z_o`` of the camera centre: ``-(gMo^-1 gMc)[2, 3]``.
    """
    return float(-(inv_pose(gMo) @ gMc)[2, 3])


def clearance_m(cfg: SweepConfig, oP: Array) -> float:
    """Room each feature needs around it (m): the disks' radius (``target.disk_radius_mm``), or for
    ``target.kind = "aruco"`` the marker's quiet zone (its side ``|oP_1 - oP_0|``,
    :meth:`vsplan.vision.fiducials.MarkerSpec.quiet_zone_m`)."""
    marker = MarkerSpec.from_config(cfg.target)
    if marker is None:
        return 1e-3 * cfg.target.disk_radius_mm
    return marker.quiet_zone_m(float(np.linalg.norm(oP[1] - oP[0])))


def _feature_disk_m(cfg: SweepConfig, oP: Array) -> float:
    """Radius (m) of the disk whose image must stay measurable: a mark's, or half a marker module (the disk
    inscribed in a module at each corner)."""
    marker = MarkerSpec.from_config(cfg.target)
    if marker is None:
        return 1e-3 * cfg.target.disk_radius_mm
    return 0.5 * marker.module_m(float(np.linalg.norm(oP[1] - oP[0])))


def min_disk_axis_px(cfg: SweepConfig, oP: Array, cMo: Array) -> float:
    """The narrowest disk image of a view (px): twice the smallest minor semi-axis of the marks' disks
    (radius ``target.disk_radius_mm``; a marker: the disk inscribed in a module at each corner) seen from the
    camera at ``cMo`` with the true intrinsics (:func:`~vsplan.vision.disk_projection.disk_image_semi_axes`)."""
    K = true_intrinsics(cfg).K
    return 2.0 * float(disk_image_semi_axes(cMo, oP, _feature_disk_m(cfg, oP), K)[:, 1].min())


def _acceptance(cfg: SweepConfig, oP: Array, gMo: Array, gMi: Array) -> tuple[str | None, Array, Array]:
    """``(reason, s_init, s_goal)``: ``reason`` is None if the geometry is accepted, else one of
    :data:`REJECTION_REASONS` (``desired_view``, ``initial_view``, ``behind_plane``, ``edge_on``, checked in
    that order)."""
    intr = true_intrinsics(cfg)
    K = intr.K
    size = intr.image_size
    acc = cfg.acceptance
    radius_px_m = max(K[0, 0], K[1, 1]) * clearance_m(cfg, oP)
    s_goal, Z_goal = _project(gMo, oP, K)
    s_init, Z_init = _project(inv_pose(gMi) @ gMo, oP, K)
    if not _visible(s_goal, Z_goal, size, cfg.margin_px, radius_px_m, acc.min_depth_m):
        return "desired_view", s_init, s_goal
    if not _visible(s_init, Z_init, size, cfg.margin_px, radius_px_m, acc.min_depth_m):
        return "initial_view", s_init, s_goal
    if min(camera_plane_side(gMo, np.eye(4)), camera_plane_side(gMo, gMi)) <= 0.0:
        return "behind_plane", s_init, s_goal
    if (
        cfg.mode == "rendered"
        and min(min_disk_axis_px(cfg, oP, gMo), min_disk_axis_px(cfg, oP, inv_pose(gMi) @ gMo)) < acc.min_disk_axis_px
    ):
        return "edge_on", s_init, s_goal
    return None, s_init, s_goal


def _calibration(cfg: SweepConfig, trial: int, K: Array, gMo: Array) -> dict[str, Any]:
    """The trial's calibration errors and noise level, from its calibration stream (drawn and file trials)."""
    cal = cfg.calibrate
    crng = trial_generator(cfg.seed, trial, STREAM_CALIBRATION)
    e_K = cal.intrinsics_error.sample(crng)
    K_hat = estimated_intrinsics(K, intrinsics_factors(e_K, cal.intrinsics_model, crng))
    e_d = cal.d_star_error.sample(crng)
    he_mm = cal.hand_eye_translation_mm.sample(crng)
    he_dir = random_unit_vector(crng)
    he_deg = cal.hand_eye_rotation_deg.sample(crng)
    he_axis = random_unit_vector(crng)
    cMc_hat = hand_eye_error(he_mm, he_deg, he_dir, he_axis)
    noise = cfg.faults.pixel_noise_px.sample(crng)
    d_star = float(abs(gMo[:3, 2] @ gMo[:3, 3]))
    return {
        "K_hat": K_hat, "intrinsics_error": e_K, "d_star": d_star, "d_star_hat": (1.0 + e_d) * d_star,
        "d_star_error": e_d, "cMc_hat": cMc_hat, "hand_eye_translation_mm": he_mm,
        "hand_eye_rotation_deg": he_deg, "noise_px": noise,
    }  # fmt: skip


def draw_scenario(cfg: SweepConfig, trial: int) -> Scenario:
    """Trial ``trial``'s scenario: drawn (deterministic in ``cfg.seed``, ``trial`` and the distributions),
    or row ``trial`` of the ``[scenarios]`` file when the config has one (:func:`scenario_from_file`).

    Raises
    ------
    ScenarioDrawError
        If no draw is accepted within ``cfg.acceptance.max_draws``.
    ScenarioFileError
        If the scenario file cannot be used, or has no row ``trial``.
    """
    if scenario_file_of(cfg) is not None:
        return scenario_from_file(cfg, trial)
    intr = true_intrinsics(cfg)
    acc = cfg.acceptance
    rng = trial_generator(cfg.seed, trial, STREAM_GEOMETRY)
    rejections = dict.fromkeys(REJECTION_REASONS, 0)
    geo: dict[str, Any] | None = None
    draws = 0
    while draws < acc.max_draws:
        draws += 1
        g = _draw_geometry(cfg, rng)
        if isinstance(g, str):
            rejections[g] += 1
            continue
        reason, s_init, s_goal = _acceptance(cfg, g["oP"], g["gMo"], g["gMi"])
        if reason is not None:
            rejections[reason] += 1
            continue
        geo = {**g, "s_goal": s_goal, "s_init": s_init}
        break
    if geo is None:
        raise ScenarioDrawError(
            f"trial {trial}: no scenario with every mark inside both images (margin {cfg.margin_px:g} px) and "
            f"both cameras on the marks' side of the target plane in {acc.max_draws} draws (rejected: "
            f"{rejections}); widen the displacement/target distributions or lower acceptance.margin_px"
        )
    return Scenario(
        trial=int(trial), intrinsics=intr, model_points=geo["oP"], gMo=geo["gMo"], gMi=geo["gMi"],
        s_goal=geo["s_goal"], s_init=geo["s_init"], rotation_deg=geo["rotation_deg"], axis=geo["axis"],
        translation_mm=geo["translation_mm"], direction=geo["direction"], side_mm=geo["side_mm"],
        tilt_deg=geo["tilt_deg"], yaw_deg=geo["yaw_deg"], offset_mm=geo["offset_mm"],
        distance_m=geo["distance_m"], n_marks=int(geo["oP"].shape[0]), draws=draws, rejections=rejections,
        target_rotvec=geo["target_rotvec"], initial_rotvec=geo["initial_rotvec"],
        **_calibration(cfg, trial, intr.K, geo["gMo"]),
    )  # fmt: skip


# ------------------------------------------------------------------------------------------ scenario files
def scenario_file_of(cfg: SweepConfig) -> Path | None:
    """The config's ``[scenarios] file`` (resolved), or None for a drawn sweep."""
    spec = getattr(cfg, "scenarios", None)
    path = None if spec is None else spec.file
    return None if path is None else Path(path)


def trial_count(cfg: SweepConfig) -> int:
    """Number of trials of the sweep: ``cfg.trials``, or the scenario file's rows when ``trials`` is not given.

    Raises
    ------
    ScenarioFileError
        If the scenario file cannot be used, or ``trials`` exceeds its rows.
    """
    path = scenario_file_of(cfg)
    if path is None:
        return cfg.trials
    rows = len(read_scenario_file(path))
    if "trials" not in cfg.model_fields_set:
        return rows
    if cfg.trials > rows:
        raise ScenarioFileError(f"{path}: trials = {cfg.trials} but the file has {rows} rows (one per trial)")
    return cfg.trials


def scenario_file_digest(path: str | Path) -> str:
    """SHA-256 of a scenario file's bytes (part of the sweep's fingerprint: an edited file is another sweep)."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as exc:
        raise ScenarioFileError(f"{path}: cannot read the scenario file ({exc.strerror or exc})") from None


def read_scenario_file(path: str | Path) -> pd.DataFrame:
    """Read and check a scenario file (``.csv``, or ``.parquet`` / ``.pq``): one row per trial.

    Columns (SI): :data:`TARGET_COLUMNS`, :data:`SIDE_COLUMN` and optionally all of :data:`INITIAL_COLUMNS`;
    other columns are ignored (a file written by :func:`write_scenario_file` keeps the drawn parameters for
    reference).

    Raises
    ------
    ScenarioFileError
        Missing or unreadable file, unknown suffix, no rows, a missing column, some but not all initial
        columns, a non-numeric or non-finite value, a side <= 0; the message names the file, column and row.
    """
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise ScenarioFileError(f"{p}: cannot read the scenario file ({exc.strerror or exc})") from None
    return _read_scenario_file(str(p.resolve()), st.st_mtime_ns, st.st_size).copy()


@lru_cache(maxsize=8)
def _read_scenario_file(path: str, _mtime_ns: int, _size: int) -> pd.DataFrame:
    p = Path(path)
    suffix = p.suffix.lower()
    try:
        if suffix == ".csv":
            df = pd.read_csv(p)
        elif suffix in (".parquet", ".pq"):
            df = pd.read_parquet(p)
        else:
            raise ScenarioFileError(f"{p}: a scenario file must be .csv or .parquet, got {suffix or 'no suffix'!r}")
    except ScenarioFileError:
        raise
    except Exception as exc:  # parser errors of pandas / pyarrow
        raise ScenarioFileError(f"{p}: cannot parse the scenario file: {exc}") from None
    if len(df) == 0:
        raise ScenarioFileError(f"{p}: the scenario file has no rows")
    missing = [c for c in (*TARGET_COLUMNS, SIDE_COLUMN) if c not in df.columns]
    if missing:
        raise ScenarioFileError(f"{p}: missing column(s) {missing} (required: {[*TARGET_COLUMNS, SIDE_COLUMN]})")
    given = [c for c in INITIAL_COLUMNS if c in df.columns]
    if given and len(given) != len(INITIAL_COLUMNS):
        absent = [c for c in INITIAL_COLUMNS if c not in df.columns]
        raise ScenarioFileError(f"{p}: give all initial-pose columns or none; missing {absent}")
    for c in (*TARGET_COLUMNS, SIDE_COLUMN, *given):
        v = pd.to_numeric(df[c], errors="coerce").to_numpy(dtype=float)
        bad = np.flatnonzero(~np.isfinite(v))
        if len(bad):
            raise ScenarioFileError(f"{p}: column {c}, row {int(bad[0])}: not a finite number ({df[c].iloc[bad[0]]!r})")
        df[c] = v
    bad = np.flatnonzero(df[SIDE_COLUMN].to_numpy() <= 0)
    if len(bad):
        raise ScenarioFileError(f"{p}: column {SIDE_COLUMN}, row {int(bad[0])}: the side must be > 0 m")
    return df


def _tilt_yaw_deg(gRo: Array) -> tuple[float, float]:
    """``(tilt, yaw)`` (deg) of ``gRo = R_tilt R_z(yaw)`` with ``R_tilt`` about an axis in the image plane
    (the drawn sweeps' parameterization, :class:`~vsplan.sweep.sweep_config.TargetSpec`)."""
    n = gRo[:, 2]
    tilt = float(np.arccos(np.clip(n[2], -1.0, 1.0)))
    axis = np.cross([0.0, 0.0, 1.0], n)
    s = float(np.linalg.norm(axis))
    R_tilt = _rotation_about(axis / s, tilt) if s > 1e-12 else np.eye(3)
    Rz = R_tilt.T @ gRo
    return float(np.rad2deg(tilt)), float(np.rad2deg(np.arctan2(Rz[1, 0], Rz[0, 0])))


def scenario_from_file(cfg: SweepConfig, trial: int) -> Scenario:
    """Trial ``trial``'s scenario from row ``trial`` of the config's scenario file.

    The square target of the row's side at ``gMo``; ``gMi`` from the row or drawn from ``[displacement]``
    (the trial's geometry stream); calibration errors and noise as for a drawn trial. A row that fails the
    acceptance gives a scenario with ``invalid`` set (and is not redrawn).
    """
    path = scenario_file_of(cfg)
    if path is None:
        raise ValueError("the sweep has no [scenarios] file")
    df = read_scenario_file(path)
    if not 0 <= trial < len(df):
        raise ScenarioFileError(f"{path}: trial {trial} has no row (the file has {len(df)} rows)")
    row = df.iloc[trial]
    side = float(row[SIDE_COLUMN])
    h = 0.5 * side
    oP = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    vec = [float(row[c]) for c in TARGET_COLUMNS]
    gMo = make_pose(rotvec_to_matrix(vec[:3]), vec[3:])
    if INITIAL_COLUMNS[0] in df.columns:
        ivec = [float(row[c]) for c in INITIAL_COLUMNS]
        gMi = make_pose(rotvec_to_matrix(ivec[:3]), ivec[3:])
        tu = np.asarray(ivec[:3])
        angle = float(np.linalg.norm(tu))
        t = -np.asarray(ivec[3:])
        norm = float(np.linalg.norm(t))
        disp = {"gMi": gMi, "initial_rotvec": np.asarray(ivec[:3]), "rotation_deg": float(np.rad2deg(angle)),
                "axis": tu / angle if angle > 0 else np.array([0.0, 0.0, 1.0]),
                "translation_mm": 1e3 * norm, "direction": t / norm if norm > 0 else np.zeros(3)}  # fmt: skip
    else:
        disp = _draw_displacement(cfg, trial_generator(cfg.seed, trial, STREAM_GEOMETRY))
    reason, s_init, s_goal = _acceptance(cfg, oP, gMo, disp["gMi"])
    invalid = ""
    if reason is not None:
        m_i, m_g = (float(image_margin_min(s, true_intrinsics(cfg).image_size)) for s in (s_init, s_goal))
        invalid = (
            f"{path.name} row {trial}: {reason} (smallest mark margins: initial {m_i:.1f} px, desired "
            f"{m_g:.1f} px, needed {cfg.margin_px:g} px plus the disk radius; camera-plane distances: goal "
            f"{camera_plane_side(gMo, np.eye(4)):.3f} m, initial {camera_plane_side(gMo, disp['gMi']):.3f} m)"
        )
    tilt, yaw = _tilt_yaw_deg(gMo[:3, :3])
    intr = true_intrinsics(cfg)
    return Scenario(
        trial=int(trial), intrinsics=intr, model_points=oP, gMo=gMo, s_goal=s_goal, s_init=s_init, **disp,
        side_mm=1e3 * side, tilt_deg=tilt, yaw_deg=yaw, offset_mm=1e3 * float(np.hypot(gMo[0, 3], gMo[1, 3])),
        distance_m=float(gMo[2, 3]), n_marks=4, draws=1, rejections=dict.fromkeys(REJECTION_REASONS, 0),
        invalid=invalid, target_rotvec=np.asarray(vec[:3]), **_calibration(cfg, trial, intr.K, gMo),
    )  # fmt: skip


def image_margin_min(s: Array, size: tuple[int, int]) -> float:
    """Smallest distance (px) of the points ``s`` (N, 2) to the image border (negative outside; NaN-safe)."""
    m = image_margin(s, size)
    return float(np.nanmin(m)) if np.isfinite(m).any() else float("nan")


def _rotvec(rotvec: Array | None, M: Array) -> Array:
    return matrix_to_rotvec(M[:3, :3]) if rotvec is None else np.asarray(rotvec, dtype=float)


def scenario_rows(scenarios: Iterable[Scenario]) -> pd.DataFrame:
    """The scenario-file rows of ``scenarios`` (square targets only): :data:`TARGET_COLUMNS`,
    :data:`SIDE_COLUMN`, :data:`INITIAL_COLUMNS`, and the trial index for reference."""
    rows = []
    for sc in scenarios:
        if sc.n_marks != 4:
            raise ValueError(f"trial {sc.trial}: a scenario file holds square targets (4 marks), got {sc.n_marks}")
        rows.append({
            "trial": sc.trial,
            **dict(zip(TARGET_COLUMNS, [*_rotvec(sc.target_rotvec, sc.gMo), *sc.gMo[:3, 3]], strict=True)),
            SIDE_COLUMN: float(np.max(np.abs(sc.model_points[:, :2]))) * 2.0,
            **dict(zip(INITIAL_COLUMNS, [*_rotvec(sc.initial_rotvec, sc.gMi), *sc.gMi[:3, 3]], strict=True)),
        })  # fmt: skip
    return pd.DataFrame(rows)


def write_scenario_file(scenarios: Iterable[Scenario], path: str | Path) -> Path:
    """Write ``scenarios`` as a scenario file (``.csv`` with 17 significant digits, or ``.parquet``):
    replaying it (``[scenarios] file = path``) reproduces their geometry."""
    p = Path(path)
    df = scenario_rows(scenarios)
    if p.suffix.lower() == ".csv":
        df.to_csv(p, index=False, float_format="%.17g")
    elif p.suffix.lower() in (".parquet", ".pq"):
        df.to_parquet(p, index=False)
    else:
        raise ScenarioFileError(f"{p}: a scenario file must be .csv or .parquet")
    return p


def thetau_deg(scenario: Scenario) -> Array:
    """``u theta`` (deg) of the scenario's ``gRi``, shape (3,)."""
    return np.rad2deg(matrix_to_rotvec(scenario.gMi[:3, :3]))
