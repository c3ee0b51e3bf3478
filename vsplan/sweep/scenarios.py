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

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vsplan._types import Array
from vsplan.camera import Intrinsics
from vsplan.errors import ScenarioDrawError  # noqa: F401  (re-exported under the old name)
from vsplan.geometry import inv_pose, make_pose, matrix_to_rotvec, rotvec_to_matrix, transform_points
from vsplan.sweep.config import SweepConfig

#: Stream numbers of a trial's seed sequence (``spawn_key = (trial, stream)``).
STREAM_GEOMETRY = 0
STREAM_CALIBRATION = 1
STREAM_NOISE = 2
STREAM_VIEWS = 3
STREAM_FAULTS = 4

#: Why a geometry draw was rejected (keys of ``Scenario.rejections``).
REJECTION_REASONS = ("marks", "desired_view", "initial_view")


def trial_generator(seed: int, trial: int, stream: int) -> np.random.Generator:
    """The generator of ``stream`` for trial ``trial`` of a sweep seeded with ``seed``.

    ``SeedSequence(seed, spawn_key=(trial, stream))`` is what ``SeedSequence(seed).spawn(trial + 1)[trial]
    .spawn(stream + 1)[stream]`` gives, computed directly (no other trial's sequence is made).
    """
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(trial), int(stream))))


def random_unit_vector(rng: np.random.Generator) -> Array:
    """Uniform direction on the unit sphere, shape (3,)."""
    while True:
        v = rng.normal(size=3)
        n = float(np.linalg.norm(v))
        if n > 1e-9:
            return v / n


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
        The drawn relative error level ``e`` (see :class:`~vsplan.sweep.config.CalibrateSpec`).
    d_star, d_star_hat : float
        True distance of the target plane to the goal camera (m), and its estimate.
    d_star_error : float
    cMc_hat : ndarray, shape (4, 4)
        Hand-eye error ``eMc^-1 eMc-hat`` (identity when there is none).
    hand_eye_translation_mm, hand_eye_rotation_deg : float
    noise_px : float
        Pixel noise standard deviation.
    draws : int
        Geometry draws made for this trial (1 = the first draw was accepted).
    rejections : dict of str to int
        Rejected draws by reason (:data:`REJECTION_REASONS`).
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

    @property
    def goal_depths(self) -> Array:
        """True depths ``Z*`` (m) of the marks in the goal camera, shape (N,)."""
        return transform_points(self.gMo, self.model_points)[:, 2]

    def margins(self) -> tuple[float, float]:
        """Smallest distance (px) of a mark to the image border in the initial and the desired image."""
        w, h = self.intrinsics.image_size

        def m(s: Array) -> float:
            return float(min(s[:, 0].min(), (w - s[:, 0]).min(), s[:, 1].min(), (h - s[:, 1]).min()))

        return m(self.s_init), m(self.s_goal)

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
    """Square corners (order of :func:`vsplan.scenarios.square_target`) + ``n_extra`` random inner marks."""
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
    w, h = size
    need = margin + radius_px_m / Z
    m = np.minimum(np.minimum(p[:, 0], w - p[:, 0]), np.minimum(p[:, 1], h - p[:, 1]))
    return bool(np.all(m >= need))


def _draw_geometry(cfg: SweepConfig, rng: np.random.Generator) -> dict[str, Any] | str:
    """One geometry draw; a dict, or the rejection reason."""
    tg, dp = cfg.target, cfg.displacement
    side = 1e-3 * tg.side_mm.sample(rng)
    tilt = tg.tilt_deg.sample(rng)
    tilt_axis_angle = rng.uniform(0.0, 2.0 * np.pi)
    yaw = tg.yaw_deg.sample(rng)
    offset = 1e-3 * tg.offset_mm.sample(rng)
    offset_angle = rng.uniform(0.0, 2.0 * np.pi)
    distance = tg.distance_m.sample(rng)
    n_extra = tg.extra_marks.sample(rng)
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
    oP = _marks(cfg, rng, side, n_extra)
    if oP is None:
        return "marks"
    tilt_axis = np.array([np.cos(tilt_axis_angle), np.sin(tilt_axis_angle), 0.0])
    gRo = _rotation_about(tilt_axis, np.deg2rad(tilt)) @ _rotation_about(np.array([0.0, 0.0, 1.0]), np.deg2rad(yaw))
    gMo = make_pose(gRo, [offset * np.cos(offset_angle), offset * np.sin(offset_angle), distance])
    gMi = make_pose(_rotation_about(axis, angle), -t)
    return {
        "oP": oP, "gMo": gMo, "gMi": gMi, "rotation_deg": float(np.rad2deg(angle)), "axis": axis,
        "translation_mm": 1e3 * norm, "direction": direction, "side_mm": 1e3 * side, "tilt_deg": tilt,
        "yaw_deg": yaw, "offset_mm": 1e3 * offset, "distance_m": distance,
    }  # fmt: skip


def draw_scenario(cfg: SweepConfig, trial: int) -> Scenario:
    """Draw trial ``trial``'s scenario (deterministic in ``cfg.seed``, ``trial`` and the distributions).

    Raises
    ------
    ScenarioDrawError
        If no draw is accepted within ``cfg.acceptance.max_draws``.
    """
    intr = true_intrinsics(cfg)
    K = intr.K
    size = intr.image_size
    acc = cfg.acceptance
    margin = cfg.margin_px
    radius_px_m = max(K[0, 0], K[1, 1]) * 1e-3 * cfg.target.disk_radius_mm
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
        s_goal, Z_goal = _project(g["gMo"], g["oP"], K)
        if not _visible(s_goal, Z_goal, size, margin, radius_px_m, acc.min_depth_m):
            rejections["desired_view"] += 1
            continue
        s_init, Z_init = _project(inv_pose(g["gMi"]) @ g["gMo"], g["oP"], K)
        if not _visible(s_init, Z_init, size, margin, radius_px_m, acc.min_depth_m):
            rejections["initial_view"] += 1
            continue
        geo = {**g, "s_goal": s_goal, "s_init": s_init}
        break
    if geo is None:
        raise ScenarioDrawError(
            f"trial {trial}: no scenario with every mark inside both images (margin {margin:g} px) in "
            f"{acc.max_draws} draws (rejected: {rejections}); widen the displacement/target distributions "
            "or lower acceptance.margin_px"
        )

    cal = cfg.calibrate
    crng = trial_generator(cfg.seed, trial, STREAM_CALIBRATION)
    e_K = cal.intrinsics_error.sample(crng)
    if cal.intrinsics_model == "scale":
        factors = np.full(4, 1.0 + e_K)
    else:
        factors = 1.0 + e_K * crng.choice([-1.0, 1.0], size=4)
    K_hat = np.array([[K[0, 0] * factors[0], 0.0, K[0, 2] * factors[2]],
                      [0.0, K[1, 1] * factors[1], K[1, 2] * factors[3]],
                      [0.0, 0.0, 1.0]])  # fmt: skip
    e_d = cal.d_star_error.sample(crng)
    he_mm = cal.hand_eye_translation_mm.sample(crng)
    he_dir = random_unit_vector(crng)
    he_deg = cal.hand_eye_rotation_deg.sample(crng)
    he_axis = random_unit_vector(crng)
    cMc_hat = make_pose(_rotation_about(he_axis, np.deg2rad(he_deg)), 1e-3 * he_mm * he_dir)
    noise = cfg.faults.pixel_noise_px.sample(crng)
    gMo = geo["gMo"]
    d_star = float(abs(gMo[:3, 2] @ gMo[:3, 3]))
    return Scenario(
        trial=int(trial), intrinsics=intr, model_points=geo["oP"], gMo=gMo, gMi=geo["gMi"],
        s_goal=geo["s_goal"], s_init=geo["s_init"], rotation_deg=geo["rotation_deg"], axis=geo["axis"],
        translation_mm=geo["translation_mm"], direction=geo["direction"], side_mm=geo["side_mm"],
        tilt_deg=geo["tilt_deg"], yaw_deg=geo["yaw_deg"], offset_mm=geo["offset_mm"],
        distance_m=geo["distance_m"], n_marks=int(geo["oP"].shape[0]), K_hat=K_hat, intrinsics_error=e_K,
        d_star=d_star, d_star_hat=(1.0 + e_d) * d_star, d_star_error=e_d, cMc_hat=cMc_hat,
        hand_eye_translation_mm=he_mm, hand_eye_rotation_deg=he_deg, noise_px=noise, draws=draws,
        rejections=rejections,
    )  # fmt: skip


def thetau_deg(scenario: Scenario) -> Array:
    """``u theta`` (deg) of the scenario's ``gRi``, shape (3,)."""
    return np.rad2deg(matrix_to_rotvec(scenario.gMi[:3, :3]))
