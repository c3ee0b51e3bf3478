"""The one closed-loop entry point: :func:`run_servo` (used by tests, sweeps, stages and the CLI).

Per frame ``k`` (time ``t = k dt``)::

    observe -> lost? (feature_lost) -> divergence? -> converged? -> timeout? -> controller.twist
            -> non-finite twist? (diverged) -> plant.apply_camera_twist -> joint limit? (joint_limit)

The loop is deterministic: the same plant state, controller, settings (and noise seed in the plant) give
the same record. This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from vsplan._types import Array
from vsplan.camera import image_margin
from vsplan.config import REGULATOR_TIME_S, ServoConfig
from vsplan.control.base import Controller, controller_twist
from vsplan.errors import InvalidInputError
from vsplan.geometry import check_rigid
from vsplan.plant import Plant

#: float64, for the features' fast copy.
_F64 = np.dtype(np.float64)

#: The closed loop's defaults: :class:`vsplan.config.ServoConfig`'s (the one place they are set).
_DEFAULTS = ServoConfig()


class Outcome(StrEnum):
    """How a closed-loop run ended. Only ``CONVERGED`` is a success."""

    #: Every feature within ``tol_px`` of ``s_goal`` and the camera within the pose tolerance of the goal,
    #: on a frame where the controller's reference has ended.
    CONVERGED = "converged"
    #: ``Observation.lost`` was set (a mark left the image, went behind the camera, was not detected).
    FEATURE_LOST = "feature_lost"
    #: ``ActuationResult.joint_limit`` was set.
    JOINT_LIMIT = "joint_limit"
    #: Non-finite twist or features, feature error beyond ``max_error_px``, or camera-target distance
    #: beyond ``max_distance_m``.
    DIVERGED = "diverged"
    #: ``max_time_s`` elapsed without any of the above.
    TIMEOUT = "timeout"


@dataclass(frozen=True, eq=False)
class ServoSettings:
    """Termination rules of :func:`run_servo`: the goal and :class:`vsplan.config.ServoConfig`'s tolerances.

    Build it with :meth:`from_config`; the defaults are :class:`~vsplan.config.ServoConfig`'s (60 s,
    0.5 px, 2 mm, 0.2 deg, 5 m), converted to SI.

    Attributes
    ----------
    s_goal : ndarray, shape (N, 2)
        Goal image points (px) for the convergence test (the *measured* desired image).
    wMc_goal : ndarray, shape (4, 4)
        Goal camera pose in the plant's world frame, for the convergence test and the final pose error.
    max_time_s : float
        Timeout (s of simulated time): the run stops with ``timeout`` at the first frame with
        ``k dt >= max_time_s`` that is not converged.
    tol_px : float
        Convergence: ``max_j |s_j - s_goal_j| <= tol_px`` (px) ...
    tol_translation_m : float
        ... and ``|wtc - wtc_goal| <= tol_translation_m`` (m) ...
    tol_rotation_rad : float
        ... and the rotation angle between ``wRc`` and ``wRc_goal`` ``<= tol_rotation_rad`` (rad).
    max_error_px : float, optional
        Divergence: ``max_j |s_j - s_goal_j|`` beyond this (px). Default: the image diagonal (a larger
        error means a measurement outside the image).
    max_distance_m : float
        Divergence: camera-to-target-origin distance beyond this (m).
    keep_images : bool
        Keep ``Observation.image`` of every frame in ``ServoResult.images``.
    max_occlusion_s : float
        Partial occlusion: with a controller that accepts unmeasured marks (``accepts_partial``, NaN rows of
        ``s``), a frame where some marks are not measured does not end the run while at least ``min_marks``
        are measured and the marks have been incomplete for at most this long (s). 0: any unmeasured mark
        ends the run (``feature_lost``).
    min_marks : int
        Marks the task needs (3: points in general position give a rank-6 interaction matrix).
    settle_s : float or None
        If given and the controller has a ``duration_s`` (a tracking reference), the timeout is that duration
        plus ``settle_s``, re-read every frame, instead of ``max_time_s``: a converged plan never times out
        for lack of time (``servo.max_time_s`` unset).
    """

    s_goal: Array
    wMc_goal: Array
    max_time_s: float = REGULATOR_TIME_S
    tol_px: float = _DEFAULTS.convergence_px
    tol_translation_m: float = _DEFAULTS.convergence_translation_mm / 1000.0
    tol_rotation_rad: float = math.radians(_DEFAULTS.convergence_rotation_deg)
    max_error_px: float | None = None
    max_distance_m: float = _DEFAULTS.max_distance_m
    keep_images: bool = False
    settle_s: float | None = None
    max_occlusion_s: float = 0.0
    min_marks: int = 3

    @classmethod
    def from_config(
        cls, servo: ServoConfig, s_goal: Array, wMc_goal: Array, *, keep_images: bool = False
    ) -> ServoSettings:
        """The termination rules of ``servo`` (mm, deg -> m, rad) for the goal ``(s_goal, wMc_goal)``."""
        return cls(
            s_goal, wMc_goal, max_time_s=servo.max_time_s if servo.max_time_s is not None else REGULATOR_TIME_S,
            settle_s=servo.settle_s if servo.max_time_s is None else None, tol_px=servo.convergence_px,
            max_occlusion_s=servo.max_occlusion_s,
            tol_translation_m=servo.convergence_translation_mm / 1000.0,
            tol_rotation_rad=math.radians(servo.convergence_rotation_deg), max_distance_m=servo.max_distance_m,
            keep_images=keep_images,
        )  # fmt: skip

    def __post_init__(self) -> None:
        s = np.asarray(self.s_goal, dtype=float)
        if s.ndim != 2 or s.shape[1] != 2 or not np.all(np.isfinite(s)):
            raise InvalidInputError(f"settings.s_goal must be a finite (N, 2) array, got shape {s.shape}")
        object.__setattr__(self, "s_goal", s)
        object.__setattr__(self, "wMc_goal", check_rigid(self.wMc_goal, "settings.wMc_goal").copy())
        for name in ("max_time_s", "tol_px", "tol_translation_m", "tol_rotation_rad", "max_distance_m"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v <= 0:
                raise InvalidInputError(f"settings.{name} must be finite and > 0, got {v}")
        if self.max_error_px is not None and not (np.isfinite(self.max_error_px) and self.max_error_px > 0):
            raise InvalidInputError(f"settings.max_error_px must be > 0, got {self.max_error_px}")
        if self.settle_s is not None and not (np.isfinite(self.settle_s) and self.settle_s > 0):
            raise InvalidInputError(f"settings.settle_s must be > 0, got {self.settle_s}")
        if not (np.isfinite(self.max_occlusion_s) and self.max_occlusion_s >= 0):
            raise InvalidInputError(f"settings.max_occlusion_s must be >= 0, got {self.max_occlusion_s}")
        if int(self.min_marks) < 1:
            raise InvalidInputError(f"settings.min_marks must be >= 1, got {self.min_marks}")


@dataclass(frozen=True)
class ServoMetrics:
    """Summary of a run. Units are in the names; NaN means "not applicable" (stated per field).

    Attributes
    ----------
    final_error_px : float
        ``max_j |s_j - s_goal_j|`` at the last frame (NaN if that frame's features were lost).
    final_translation_error_mm, final_rotation_error_deg : float
        Camera pose error w.r.t. ``wMc_goal`` at the last observed frame.
    max_tracking_error_px : float
        ``max_k max_j |s_j - s*_j|`` over the frames where the controller reported ``s_star`` (NaN if none).
    min_margin_px : float
        Smallest distance of a measured point to the image border over the frames with no lost mark.
    max_distance_m, initial_distance_m : float
        Camera-to-target-origin distance: maximum over the run, and at frame 0 (retreat = difference).
    max_joint_velocity : float
        ``max |joint velocity|`` over the run (rad/s or m/s); NaN for a plant without joints.
    iterations : int
        Number of twists applied to the plant.
    sim_time_s : float
        ``iterations * dt``.
    """

    final_error_px: float
    final_translation_error_mm: float
    final_rotation_error_deg: float
    max_tracking_error_px: float
    min_margin_px: float
    max_distance_m: float
    initial_distance_m: float
    max_joint_velocity: float
    iterations: int
    sim_time_s: float

    def as_dict(self) -> dict[str, float | int]:
        """Plain dict (for metrics.json)."""
        return asdict(self)


@dataclass
class ServoResult:
    """A closed-loop run: outcome, per-frame record, metrics.

    Attributes
    ----------
    outcome : Outcome
    message : str
        Why it ended (for ``feature_lost`` the plant's ``Observation.lost`` reason).
    frame : int
        Index of the frame on which the outcome was decided.
    record : dict of str to ndarray
        Columnar per-frame record, ``F`` frames (0 .. ``frame``):

        ``t`` (F,) s; ``k`` (F,) int; ``s`` (F, N, 2) measured px; ``s_star`` (F, N, 2) px, the reference the
        measurement is compared with: the controller's reference at the frame ``s`` was measured at (a stale or
        late measurement's own, ``info["s_star_measured"]``), NaN where the controller has no time-varying
        reference; ``error_px`` (F,) ``max_j |s_j - s_goal_j|``;
        ``tracking_error_px`` (F,) ``max_j |s_j - s*_j|`` (NaN without ``s_star``); ``twist`` (F, 6)
        (m/s, rad/s; NaN on the last frame, where no twist was applied, unless the run ended on a joint
        limit or a non-finite twist); ``joint_positions``, ``joint_velocities`` (F, J) (NaN where no
        actuation happened); ``wMc`` (F, 4, 4) true camera pose; ``translation_error_m``,
        ``rotation_error_rad`` (F,) vs ``wMc_goal``; ``margin_px`` (F,) smallest image margin of the
        measured points; ``distance_m`` (F,) camera-target distance; ``lost`` (F,) bool (some mark not
        measured); ``marks_used`` (F, N) bool, the marks the controller used (none on frames without a twist).
        On a partially occluded frame ``error_px`` is over the measured marks and the margin and tracking
        error are NaN.
    info : list of dict
        The controller's ``info`` per frame (``{}`` on frames without a twist).
    metrics : ServoMetrics
    compute_time_s : ndarray, shape (F,)
        Wall time of the control computation per frame (``controller.twist`` and the loop's bookkeeping,
        excluding ``plant.observe`` / ``plant.apply_camera_twist``). Not part of the deterministic record.
    images : list of ndarray or None
        ``Observation.image`` per frame when ``settings.keep_images``.
    events : list of dict
        The controller's events in order (``info["event"]``: a replan's ``t``, ``frame``, ``cause``, ...).
    """

    outcome: Outcome
    message: str
    frame: int
    record: dict[str, Array]
    info: list[dict[str, Any]]
    metrics: ServoMetrics
    compute_time_s: Array
    images: list[Any] | None = field(default=None)
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def converged(self) -> bool:
        """True only for ``Outcome.CONVERGED``."""
        return self.outcome is Outcome.CONVERGED


def _rotation_angle(Ra_T: Array, Rb: Array) -> float:
    """Angle (rad) of ``Ra^T Rb`` (given ``Ra^T``), accurate near 0 and pi (atan2 of sine and cosine parts)."""
    return _angle_of((Ra_T @ Rb).tolist())


def _angle_of(D: list[list[float]]) -> float:
    """Rotation angle (rad) of the rotation matrix ``D`` (nested lists)."""
    (d00, d01, d02), (d10, d11, d12), (d20, d21, d22) = D
    c = 0.5 * (d00 + d11 + d22 - 1.0)
    sx, sy, sz = d21 - d12, d02 - d20, d10 - d01
    return math.atan2(0.5 * math.sqrt(sx * sx + sy * sy + sz * sz), c)


def run_servo(
    plant: Plant,
    controller: Controller,
    settings: ServoSettings,
    on_frame: Callable[[dict[str, Any], dict[str, Any], Any], None] | None = None,
) -> ServoResult:
    """Run the closed loop until an outcome is reached.

    Parameters
    ----------
    plant : Plant
        Moves the camera and measures the features (:class:`vsplan.servo.projection.ProjectionPlant` or
        the PyBullet plant); its current state is the initial state. The target is assumed static.
    controller : Controller
        Reset before the first frame.
    settings : ServoSettings
    on_frame : callable, optional
        Called after every frame with ``(frame, info, image)``: the frame's record entries (the keys of
        ``ServoResult.record``, one frame), the controller's info and the observed image (or ``None``).
        The pipeline's servo stage streams its log from here, so a killed run keeps what it wrote.

    Returns
    -------
    ServoResult
        ``outcome`` is ``converged`` only if the convergence rule held on an observed frame (see
        :class:`ServoSettings`), evaluated only where ``controller.reference_ended(k)``.
    """
    from vsplan.servo._kernels import max_sq_dist  # numba (as the projection plant): imported with the first run

    s_goal = settings.s_goal
    n = s_goal.shape[0]
    shape = (n, 2)
    goal_c = np.ascontiguousarray(s_goal)  # the compiled error's argument (float64, C order)
    dt = float(plant.dt)
    w, h = plant.image_size
    max_err = settings.max_error_px if settings.max_error_px is not None else math.hypot(w, h)
    controller.reset()

    def timeout_frame() -> int:
        budget_s = settings.max_time_s
        duration = getattr(controller, "duration_s", None)
        if settings.settle_s is not None and duration is not None:
            budget_s = float(duration) + settings.settle_s  # the reference's duration + the settle allowance
        return max(0, math.ceil(budget_s / dt - 1e-9))

    k_timeout = timeout_frame()
    Rg_T = settings.wMc_goal[:3, :3].T.copy()
    tg = settings.wMc_goal[:3, 3].tolist()
    wMo = np.array(plant.target_pose(), dtype=float)
    to = wMo[:3, 3].tolist()
    moving = bool(getattr(plant, "moves_target", False))  # the goal pose moves with the target
    oMc_goal = np.linalg.inv(wMo) @ settings.wMc_goal
    partial_ok = bool(getattr(controller, "accepts_partial", False)) and settings.max_occlusion_s > 0
    occluded = 0  # consecutive frames with some mark not measured
    events: list[dict[str, Any]] = []
    all_marks = np.ones(n, dtype=bool)
    no_marks = np.zeros(n, dtype=bool)
    tol_px, tol_t, tol_r = settings.tol_px, settings.tol_translation_m, settings.tol_rotation_rad
    max_dist = settings.max_distance_m

    rows: list[tuple[Any, ...]] = []  # one tuple per frame, in the order of _RECORD_KEYS
    infos: list[dict[str, Any]] = []
    ctime: list[float] = []
    images: list[Any] | None = [] if settings.keep_images else None
    nan_s = np.full((n, 2), np.nan)
    nan_T = np.full(6, np.nan)
    n_joints: int | None = None
    iterations = 0
    k = 0
    perf = time.perf_counter
    stream = on_frame is not None
    while True:
        obs = plant.observe()
        wMc = plant.camera_pose()  # copies (here and below): the record must not alias plant buffers
        wMc = wMc.copy() if type(wMc) is np.ndarray and wMc.dtype is _F64 else np.array(wMc, dtype=float)
        c0 = perf()
        f = obs.features
        # a C-ordered float64 copy (the record must not alias the plant's buffer): 1/3 of array()'s cost
        s = f.copy() if type(f) is np.ndarray and f.dtype is _F64 else np.array(f, dtype=float)
        if s.shape != shape:
            raise InvalidInputError(f"plant returned features of shape {s.shape}, expected {(n, 2)}")
        if moving:
            wMo_k = plant.target_pose()
            if not np.array_equal(wMo_k, wMo):
                wMo = np.array(wMo_k, dtype=float)
                wMg = wMo @ oMc_goal
                Rg_T, tg, to = wMg[:3, :3].T.copy(), wMg[:3, 3].tolist(), wMo[:3, 3].tolist()
        lost = obs.lost is not None
        partial = False
        if not lost:
            occluded = 0
            err = math.sqrt(max_sq_dist(s, goal_c))  # _max_sq_dist compiled (bit for bit)
        elif partial_ok:
            seen = np.isfinite(s).all(axis=1)
            n_seen = int(seen.sum())
            occluded += 1
            # partial only where the plant marks the unmeasured marks NaN (a lost frame with every feature finite
            # does not say which mark is lost)
            partial = n_seen < n and n_seen >= settings.min_marks and occluded * dt <= settings.max_occlusion_s + 1e-9
            if partial:
                d = s[seen] - s_goal[seen]
                err = math.sqrt(float(np.einsum("ij,ij->i", d, d).max()))
        else:
            occluded = 0
        if lost and not partial:
            err = math.sqrt(max_sq_dist(s, goal_c))
        t = [wMc.item(3), wMc.item(7), wMc.item(11)]  # wMc[:3, 3], at half the cost of slicing
        et = math.dist(t, tg)
        dist = math.dist(t, to)
        # Record-only values (margin, tracking error, rotation error) are computed once for all frames in
        # _finish, vectorized with the same arithmetic, unless on_frame streams them frame by frame. The
        # rotation error is computed here when a decision needs it.
        er = margin = None
        if stream:
            margin = float(image_margin(s, (w, h)).min())
            er = _rotation_angle(Rg_T, wMc[:3, :3])
        s_star, tracking_err, T = nan_s, math.nan, nan_T
        q = qd = None
        saturated = False
        used = no_marks
        info: dict[str, Any] = {}
        outcome: Outcome | None = None
        message = ""
        if images is not None:
            images.append(obs.image)

        if lost and not partial:
            outcome, message = Outcome.FEATURE_LOST, obs.lost
            if partial_ok and n_seen == n:
                pass
            elif partial_ok and n_seen < settings.min_marks:
                message += f" ({n_seen} of {n} marks measured, {settings.min_marks} needed)"
            elif partial_ok:
                message += (f" (marks incomplete for {occluded * dt:.2f} s > servo.max_occlusion_s = "
                            f"{settings.max_occlusion_s:g} s)")  # fmt: skip
        elif not err <= max_err:  # also NaN
            outcome, message = Outcome.DIVERGED, (f"non-finite features at frame {k}" if not math.isfinite(err) else
                                                  f"feature error {err:.1f} px > {max_err:.1f} px")  # fmt: skip
        elif dist > max_dist:
            outcome, message = Outcome.DIVERGED, f"camera-target distance {dist:.3f} m > {max_dist:.3f} m"
        elif (
            not lost
            and err <= tol_px
            and et <= tol_t
            and (er if er is not None else (er := _rotation_angle(Rg_T, wMc[:3, :3]))) <= tol_r
            and controller.reference_ended(k)
        ):
            outcome, message = Outcome.CONVERGED, (
                f"error {err:.3f} px, {et * 1e3:.3f} mm, {math.degrees(er):.4f} deg at t = {k * dt:.2f} s"
            )
        elif k >= k_timeout:
            er = er if er is not None else _rotation_angle(Rg_T, wMc[:3, :3])
            outcome, message = Outcome.TIMEOUT, (
                f"no convergence after {k * dt:.2f} s (error {err:.2f} px, {et * 1e3:.2f} mm, "
                f"{math.degrees(er):.3f} deg)"
            )
        else:
            stamp = obs.frame  # the frame the features were measured at, when the plant stamps them
            T, info = controller.twist(s, k) if stamp is None else controller_twist(controller, s, k, stamp)
            if type(T) is not np.ndarray or T.dtype is not _F64:
                T = np.asarray(T, dtype=float)
            used = info.get("marks_used", all_marks)
            if "event" in info:
                events.append(dict(info["event"]))
                k_timeout = timeout_frame()  # a new reference (replan) has a new duration
            ref = info.get("s_star_measured", info.get("s_star"))  # a stale measurement: its own frame's reference
            if ref is not None:
                s_star = ref
                if stream:
                    tracking_err = math.sqrt(max_sq_dist(s, np.ascontiguousarray(ref, dtype=float).reshape(shape)))
            if info.get("lost"):
                outcome, message = Outcome.FEATURE_LOST, f"{obs.lost}; {info['lost']}" if lost else str(info["lost"])
            elif T.shape != (6,) or not math.isfinite(sum(T.tolist())):
                why = info.get("failure", "")
                outcome, message = Outcome.DIVERGED, f"non-finite twist at frame {k}" + (f" ({why})" if why else "")
        if outcome is None:
            c1 = perf()
            act = plant.apply_camera_twist(T)
            c0 += perf() - c1  # exclude the plant from the compute time
            iterations += 1
            q, qd = act.joint_positions, act.joint_velocities  # made float arrays in _finish (stacked once)
            saturated = bool(act.saturated)
            if n_joints is None:
                n_joints = len(q)
            if act.joint_limit is not None:
                outcome, message = Outcome.JOINT_LIMIT, act.joint_limit
        row = (k * dt, k, s, s_star, err, tracking_err, T, q, qd, wMc, et, er, margin, dist, lost, saturated, used)
        rows.append(row)
        infos.append(info)
        if on_frame is not None:
            on_frame(dict(zip(_RECORD_KEYS, row, strict=True)), info, obs.image)
        ctime.append(perf() - c0)
        if outcome is not None:
            break
        k += 1

    result = _finish(rows, infos, ctime, images, outcome, message, k, iterations, dt, n_joints or 0, Rg_T, (w, h))
    result.events = events
    return result


#: The keys of ``ServoResult.record`` (and of the frame dict given to ``on_frame``), in row order.
_RECORD_KEYS = (
    "t", "k", "s", "s_star", "error_px", "tracking_error_px", "twist", "joint_positions", "joint_velocities",
    "wMc", "translation_error_m", "rotation_error_rad", "margin_px", "distance_m", "lost", "velocity_saturated",
    "marks_used",
)  # fmt: skip


def _max_sq_dist(p: list[float], q: list[float]) -> float:
    """``max_j |p_j - q_j|^2`` on flat lists ``(u_0, v_0, u_1, v_1, ...)`` (px^2): what
    ``np.einsum("ij,ij->i", d, d).max()`` gives for ``d = p - q``, bit for bit, NaN included (a NaN term makes the
    result NaN), without numpy's per-call cost."""
    if len(p) != len(q):
        raise ValueError(f"_max_sq_dist: {len(p)} and {len(q)} coordinates")
    m = 0.0
    for i in range(0, len(p), 2):
        du = p[i] - q[i]
        dv = p[i + 1] - q[i + 1]
        d2 = du * du + dv * dv
        if d2 > m or d2 != d2:
            m = d2
    return m


def _record_only_columns(
    record: dict[str, Array], late: dict[str, list[Any]], Rg_T: Array, image_size: tuple[int, int]
) -> dict[str, Array]:
    """``margin_px``, ``tracking_error_px``, ``rotation_error_rad`` of every frame, vectorized.

    Each is what the per-frame expression gives, bit for bit: the margin (:func:`vsplan.camera.image_margin`,
    a min is exact), the tracking error ``sqrt(max_j |s_j - s*_j|^2)`` with the same products and sums as
    ``np.einsum`` (NaN where there is no reference), the rotation angle from the batched ``Rg^T wRc``
    (numpy's batched matmul gives the per-matrix product exactly) with the scalar formula of
    :func:`_rotation_angle` (compiled: :func:`vsplan.servo._kernels.rotation_angles`). So the margin and the
    tracking error equal the ones ``on_frame`` was given, and a rotation error computed in the loop (for a
    decision, or for ``on_frame``) is kept as it is.
    """
    S = record["s"]
    margin = image_margin(S.reshape(-1, 2), image_size).reshape(S.shape[:2]).min(axis=1)
    D = S - record["s_star"]
    tracking = np.sqrt((D[..., 0] * D[..., 0] + D[..., 1] * D[..., 1]).max(axis=1))
    from vsplan.servo._kernels import rotation_angles  # numba: _angle_of compiled (bit for bit)

    rot = late["rotation_error_rad"]
    todo = [i for i, v in enumerate(rot) if v is None]
    rotation = np.array(rot, dtype=float)  # None -> NaN, filled below
    if todo:
        angles = np.empty(len(todo))
        rotation_angles(np.ascontiguousarray(np.matmul(Rg_T, record["wMc"][todo, :3, :3])), angles)
        rotation[todo] = angles
    return {"margin_px": margin, "tracking_error_px": tracking, "rotation_error_rad": rotation}


def _finish(
    rows: list[tuple[Any, ...]],
    infos: list[dict[str, Any]],
    ctime: list[float],
    images: list[Any] | None,
    outcome: Outcome,
    message: str,
    frame: int,
    iterations: int,
    dt: float,
    n_joints: int,
    Rg_T: Array,
    image_size: tuple[int, int],
) -> ServoResult:
    nan_j = np.full(n_joints, np.nan)
    rec = dict(zip(_RECORD_KEYS, (list(col) for col in zip(*rows, strict=True)), strict=True))
    for key in ("joint_positions", "joint_velocities"):
        rec[key] = [nan_j if v is None else v for v in rec[key]]
    late = {key: rec.pop(key) for key in ("margin_px", "tracking_error_px", "rotation_error_rad")}
    record: dict[str, Array] = {key: np.array(v) for key, v in rec.items()}
    for key in ("joint_positions", "joint_velocities"):
        record[key] = np.asarray(record[key], dtype=float)
    record.update(_record_only_columns(record, late, Rg_T, image_size))
    record = {key: record[key] for key in _RECORD_KEYS}
    record["k"] = record["k"].astype(int)
    record["lost"] = record["lost"].astype(bool)
    record["velocity_saturated"] = record["velocity_saturated"].astype(bool)
    record["marks_used"] = record["marks_used"].astype(bool).reshape(len(infos), -1)
    record["joint_positions"] = record["joint_positions"].reshape(len(infos), n_joints)
    record["joint_velocities"] = record["joint_velocities"].reshape(len(infos), n_joints)

    last_ok = not record["lost"][-1]
    tracking = record["tracking_error_px"]
    margins = record["margin_px"][~record["lost"]]
    jv = record["joint_velocities"]
    metrics = ServoMetrics(
        final_error_px=float(record["error_px"][-1]) if last_ok else math.nan,
        final_translation_error_mm=float(record["translation_error_m"][-1] * 1e3),
        final_rotation_error_deg=float(np.degrees(record["rotation_error_rad"][-1])),
        max_tracking_error_px=float(np.nanmax(tracking)) if np.any(np.isfinite(tracking)) else math.nan,
        min_margin_px=float(margins.min()) if margins.size else math.nan,
        max_distance_m=float(record["distance_m"].max()),
        initial_distance_m=float(record["distance_m"][0]),
        max_joint_velocity=float(np.nanmax(np.abs(jv))) if np.any(np.isfinite(jv)) else math.nan,
        iterations=iterations,
        sim_time_s=iterations * dt,
    )
    return ServoResult(outcome, message, frame, record, infos, metrics, np.array(ctime), images)

