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
from collections import deque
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
from vsplan.geometry import check_rigid, fast_matrix_to_rotvec
from vsplan.plant import Plant

#: Width of the noise band of the convergence test under noise, in standard deviations of the windowed feature
#: error at rest (:meth:`ServoSettings.image_tolerance_px`): a 2-D Gaussian error leaves a radius of 3 sigma with
#: probability exp(-4.5) = 1.1 % per mark.
NOISE_BAND_SIGMAS = 3.0
#: The same coverage for the pose (6 degrees of freedom): ``scipy.stats.chi2.ppf(erf(3 / sqrt(2)), 6)``.
POSE_BAND_CHI2 = 20.062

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
    r"""Termination rules of :func:`run_servo`: the goal and :class:`vsplan.config.ServoConfig`'s tolerances.

    Build it with :meth:`from_config`; the defaults are :class:`~vsplan.config.ServoConfig`'s, in SI.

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
        Divergence: ``max_j |s_j - s_goal_j|`` beyond this (px); default the image diagonal.
    max_distance_m : float
        Divergence: camera-to-target-origin distance beyond this (m).
    keep_images : bool
        Keep every ``Observation.image`` in ``ServoResult.images``.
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
    noise_px : float
        Standard deviation (px, per coordinate) of the measurement noise, declared or measured at the goal;
        0: exact measurements, the one-frame rule above. With ``noise_px > 0`` the rule is judged on means
        over the last ``window_frames`` frames, none of them lost (:meth:`image_tolerance_px`):

        .. math:: \max_j \Big|\frac{1}{W}\sum_{i=k-W+1}^{k} (s_{ij} - s^*_j)\Big| \le
                  \max\Big(\text{tol}_{px},\ 3\sigma\sqrt{1/W + 1/N}\Big)

        (``sigma_e = sigma sqrt(1/W + 1/N)``: the standard deviation of the windowed error at rest, the
        window's own noise plus that of a desired image averaged over ``N = teach_frames`` frames), and the
        camera's pose error ``e = (t, u theta)`` w.r.t. ``wMc_view`` (in that frame), averaged over the same
        window, within ``tol_translation_m`` and ``tol_rotation_rad``, or (with ``view_information``)
        indistinguishable from it under the noise: ``e^T J^T J e <= 20.06 sigma_e^2`` (the 3-sigma coverage
        of a chi-square with 6 degrees of freedom, :data:`POSE_BAND_CHI2`): where the image does not
        determine the pose to the tolerance (a small far target), the noise-driven motion along the weakly
        observed directions is not a failure to converge.
    teach_frames, window_frames : int
        ``N``, the frames the desired image ``s_goal`` was averaged over (teach by showing), and ``W`` above.
    wMc_view : ndarray, shape (4, 4), optional
        The camera pose from which ``s_goal`` is seen exactly (the pose the measured desired image implies),
        for the pose criterion when ``noise_px > 0``; default ``wMc_goal``. The record's and the metrics' pose
        errors stay w.r.t. ``wMc_goal``.
    view_information : ndarray, shape (6, 6), optional
        ``J^T J`` of the image at the view pose (px^2 per m^2 / rad^2, :func:`vsplan.teach.view_information`).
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
    noise_px: float = 0.0
    teach_frames: int = 1
    window_frames: int = _DEFAULTS.convergence_window_frames
    wMc_view: Array | None = None
    view_information: Array | None = None

    @classmethod
    def from_config(
        cls,
        servo: ServoConfig,
        s_goal: Array,
        wMc_goal: Array,
        *,
        keep_images: bool = False,
        noise_px: float = 0.0,
        teach_frames: int = 1,
        wMc_view: Array | None = None,
        view_information: Array | None = None,
    ) -> ServoSettings:
        """The termination rules of ``servo`` (mm, deg -> m, rad) for the goal ``(s_goal, wMc_goal)``; with
        noise (``noise_px > 0``) judged over ``servo.convergence_window_frames`` against ``wMc_view``."""
        return cls(
            s_goal, wMc_goal, max_time_s=servo.max_time_s if servo.max_time_s is not None else REGULATOR_TIME_S,
            settle_s=servo.settle_s if servo.max_time_s is None else None, tol_px=servo.convergence_px,
            max_occlusion_s=servo.max_occlusion_s,
            tol_translation_m=servo.convergence_translation_mm / 1000.0,
            tol_rotation_rad=math.radians(servo.convergence_rotation_deg), max_distance_m=servo.max_distance_m,
            keep_images=keep_images, noise_px=noise_px, teach_frames=teach_frames,
            window_frames=servo.convergence_window_frames, wMc_view=wMc_view, view_information=view_information,
        )  # fmt: skip

    def image_tolerance_px(self) -> float:
        """The image threshold (px): ``tol_px``, widened to three standard deviations of the windowed error at
        rest when the noise makes that larger (see :class:`ServoSettings`; ``tol_px`` when noise-free)."""
        if self.noise_px <= 0:
            return self.tol_px
        return max(self.tol_px, NOISE_BAND_SIGMAS * self.window_sigma_px())

    def window_sigma_px(self) -> float:
        """``sigma_e = noise_px sqrt(1/W + 1/N)`` (px): the windowed error's standard deviation at rest."""
        return self.noise_px * math.sqrt(1.0 / self.window_frames + 1.0 / self.teach_frames)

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
        if not (np.isfinite(self.noise_px) and self.noise_px >= 0):
            raise InvalidInputError(f"settings.noise_px must be finite and >= 0, got {self.noise_px}")
        for name in ("teach_frames", "window_frames"):
            if int(getattr(self, name)) < 1:
                raise InvalidInputError(f"settings.{name} must be >= 1, got {getattr(self, name)}")
        if self.wMc_view is not None:
            object.__setattr__(self, "wMc_view", check_rigid(self.wMc_view, "settings.wMc_view").copy())
        if self.view_information is not None:
            info = np.asarray(self.view_information, dtype=float)
            if info.shape != (6, 6) or not np.all(np.isfinite(info)):
                raise InvalidInputError(f"settings.view_information must be a finite (6, 6) array, got {info.shape}")
            object.__setattr__(self, "view_information", info)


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
    *,
    compiled: bool = True,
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
    compiled : bool
        Run the common frames of a noise-free projection plant and the tracking law compiled
        (:mod:`vsplan.servo.compiled`: the same record bit for bit, many times faster); False: every frame through
        the readable loop below.

    Returns
    -------
    ServoResult
        ``outcome`` is ``converged`` only if the convergence rule held on an observed frame (see
        :class:`ServoSettings`), evaluated only where ``controller.reference_ended(k)``.
    """
    loop = _ServoLoop(plant, controller, settings, on_frame)
    fast = None
    if compiled:
        from vsplan.servo.compiled import compiled_frames

        fast = compiled_frames(loop)
    while True:
        if fast is not None:
            fast.run(loop)  # the common frames from loop.k, compiled; loop.k: the first one left to frame()
        if loop.frame():
            break
        loop.k += 1
    result = _finish(loop.rows, loop.infos, loop.ctime, loop.images, loop.outcome, loop.message, loop.k,
                     loop.iterations, loop.dt, loop.n_joints or 0, loop.Rg_T, (loop.w, loop.h))  # fmt: skip
    result.events = loop.events
    return result


class _ServoLoop:
    """The state of one :func:`run_servo` between frames, and its per-frame steps.

    :meth:`frame` runs one frame: :meth:`_measure` (features, the feature error, a partial occlusion),
    :meth:`_decide` (lost, diverged, converged, timeout, in that order), :meth:`_control` (the controller's
    twist and what it reports) and :meth:`_actuate` (the plant moves); the frame's row is appended to
    :attr:`rows` in the order of :data:`_RECORD_KEYS`.
    """

    def __init__(
        self,
        plant: Plant,
        controller: Controller,
        settings: ServoSettings,
        on_frame: Callable[[dict[str, Any], dict[str, Any], Any], None] | None,
    ) -> None:
        from vsplan.servo._kernels import max_sq_dist  # numba (as the projection plant): imported with the first run

        self.max_sq_dist = max_sq_dist
        self.plant, self.controller, self.settings, self.on_frame = plant, controller, settings, on_frame
        s_goal = settings.s_goal
        self.n = s_goal.shape[0]
        self.shape = (self.n, 2)
        self.goal_c = np.ascontiguousarray(s_goal)  # the compiled error's argument (float64, C order)
        self.dt = float(plant.dt)
        self.w, self.h = plant.image_size
        self.max_err = settings.max_error_px if settings.max_error_px is not None else math.hypot(self.w, self.h)
        controller.reset()
        self.k_timeout = self.timeout_frame()
        self.Rg_T = settings.wMc_goal[:3, :3].T.copy()
        self.tg = settings.wMc_goal[:3, 3].tolist()
        self.wMo = np.array(plant.target_pose(), dtype=float)
        self.to = self.wMo[:3, 3].tolist()
        self.moving = bool(getattr(plant, "moves_target", False))  # the goal pose moves with the target
        self.oMc_goal = np.linalg.inv(self.wMo) @ settings.wMc_goal
        self.partial_ok = bool(getattr(controller, "accepts_partial", False)) and settings.max_occlusion_s > 0
        self.occluded = 0  # consecutive frames with some mark not measured
        self.events: list[dict[str, Any]] = []
        self.all_marks = np.ones(self.n, dtype=bool)
        self.no_marks = np.zeros(self.n, dtype=bool)
        self.rows: list[tuple[Any, ...]] = []  # one tuple per frame, in the order of _RECORD_KEYS
        self.infos: list[dict[str, Any]] = []
        self.ctime: list[float] = []
        self.images: list[Any] | None = [] if settings.keep_images else None
        self.nan_s = np.full((self.n, 2), np.nan)
        self.nan_T = np.full(6, np.nan)
        self.n_joints: int | None = None
        self.iterations = 0
        self.k = 0
        self.stream = on_frame is not None
        self.outcome: Outcome | None = None
        self.message = ""
        # under noise (settings.noise_px > 0): the windowed rule, against the pose the desired image implies
        self.noisy = settings.noise_px > 0
        wMv = settings.wMc_view if settings.wMc_view is not None else settings.wMc_goal
        self.oMc_view = np.linalg.inv(self.wMo) @ wMv
        self.Rv_T, self.tv = wMv[:3, :3].T.copy(), wMv[:3, 3].copy()
        self.tol_img = settings.image_tolerance_px()
        W = settings.window_frames
        self.win: tuple[deque[Array], deque[Array], deque[Array]] = (deque(maxlen=W), deque(maxlen=W), deque(maxlen=W))

    def timeout_frame(self) -> int:
        """The frame at which the run times out: ``max_time_s``, or the reference's duration + ``settle_s``."""
        budget_s = self.settings.max_time_s
        duration = getattr(self.controller, "duration_s", None)
        if self.settings.settle_s is not None and duration is not None:
            budget_s = float(duration) + self.settings.settle_s  # the reference's duration + the settle allowance
        return max(0, math.ceil(budget_s / self.dt - 1e-9))

    def frame(self) -> bool:
        """One frame: measure, decide, control, actuate, record. True when the run has ended."""
        perf = time.perf_counter
        obs = self.plant.observe()
        wMc = self.plant.camera_pose()  # copies (here and below): the record must not alias plant buffers
        wMc = wMc.copy() if type(wMc) is np.ndarray and wMc.dtype is _F64 else np.array(wMc, dtype=float)
        c0 = perf()
        s, lost, partial, err, n_seen = self._measure(obs)
        if self.noisy:
            self._push(s, wMc, lost or partial)
        t = [wMc.item(3), wMc.item(7), wMc.item(11)]  # wMc[:3, 3], at half the cost of slicing
        et = math.dist(t, self.tg)
        dist = math.dist(t, self.to)
        # Record-only values (margin, tracking error, rotation error) are computed once for all frames in
        # _finish, vectorized with the same arithmetic, unless on_frame streams them frame by frame. The
        # rotation error is computed here when a decision needs it.
        er = margin = None
        if self.stream:
            margin = float(image_margin(s, (self.w, self.h)).min())
            er = _rotation_angle(self.Rg_T, wMc[:3, :3])
        if self.images is not None:
            self.images.append(obs.image)
        outcome, message, er = self._decide(obs, wMc, lost, partial, err, n_seen, et, er, dist)
        s_star, tracking_err, T, used, info = self.nan_s, math.nan, self.nan_T, self.no_marks, {}
        if outcome is None:
            outcome, message, T, info, used, s_star, tracking_err = self._control(obs, s, lost)
        q = qd = None
        saturated = False
        if outcome is None:
            c1 = perf()
            q, qd, saturated, outcome, message = self._actuate(T)
            c0 += perf() - c1  # exclude the plant from the compute time
        row = (self.k * self.dt, self.k, s, s_star, err, tracking_err, T, q, qd, wMc, et, er, margin, dist, lost,
               saturated, used)  # fmt: skip
        self.rows.append(row)
        self.infos.append(info)
        if self.on_frame is not None:
            self.on_frame(dict(zip(_RECORD_KEYS, row, strict=True)), info, obs.image)
        self.ctime.append(perf() - c0)
        self.outcome, self.message = outcome, message
        return outcome is not None

    def _measure(self, obs: Any) -> tuple[Array, bool, bool, float, int]:
        """The frame's features ``s`` (a float64 copy), whether a mark is lost, whether the frame is partial
        (some marks unmeasured, still enough of them), the feature error (px) and the measured marks' count.

        Follows a moving target's goal pose first (``plant.moves_target``)."""
        f = obs.features
        # a C-ordered float64 copy (the record must not alias the plant's buffer): 1/3 of array()'s cost
        s = f.copy() if type(f) is np.ndarray and f.dtype is _F64 else np.array(f, dtype=float)
        n = self.n
        if s.shape != self.shape:
            raise InvalidInputError(f"plant returned features of shape {s.shape}, expected {(n, 2)}")
        if self.moving:
            wMo_k = self.plant.target_pose()
            if not np.array_equal(wMo_k, self.wMo):
                self.wMo = np.array(wMo_k, dtype=float)
                wMg = self.wMo @ self.oMc_goal
                self.Rg_T, self.tg, self.to = wMg[:3, :3].T.copy(), wMg[:3, 3].tolist(), self.wMo[:3, 3].tolist()
                wMv = self.wMo @ self.oMc_view
                self.Rv_T, self.tv = wMv[:3, :3].T.copy(), wMv[:3, 3].copy()
        lost = obs.lost is not None
        partial = False
        n_seen = n
        err = math.nan
        st = self.settings
        if not lost:
            self.occluded = 0
            err = math.sqrt(self.max_sq_dist(s, self.goal_c))  # _max_sq_dist compiled (bit for bit)
        elif self.partial_ok:
            seen = np.isfinite(s).all(axis=1)
            n_seen = int(seen.sum())
            self.occluded += 1
            # partial only where the plant marks the unmeasured marks NaN (a lost frame with every feature finite
            # does not say which mark is lost)
            partial = (n_seen < n and n_seen >= st.min_marks
                       and self.occluded * self.dt <= st.max_occlusion_s + 1e-9)  # fmt: skip
            if partial:
                d = s[seen] - st.s_goal[seen]
                err = math.sqrt(float(np.einsum("ij,ij->i", d, d).max()))
        else:
            self.occluded = 0
        if lost and not partial:
            err = math.sqrt(self.max_sq_dist(s, self.goal_c))
        return s, lost, partial, err, n_seen

    def _decide(
        self,
        obs: Any,
        wMc: Array,
        lost: bool,
        partial: bool,
        err: float,
        n_seen: int,
        et: float,
        er: float | None,
        dist: float,
    ) -> tuple[Outcome | None, str, float | None]:
        """The outcome decided before the controller runs (None: none), its message, and the rotation error
        (rad) if it was computed."""
        st, k, dt = self.settings, self.k, self.dt
        if lost and not partial:
            message = obs.lost
            if self.partial_ok and n_seen == self.n:
                pass
            elif self.partial_ok and n_seen < st.min_marks:
                message += f" ({n_seen} of {self.n} marks measured, {st.min_marks} needed)"
            elif self.partial_ok:
                message += (f" (marks incomplete for {self.occluded * dt:.2f} s > servo.max_occlusion_s = "
                            f"{st.max_occlusion_s:g} s)")  # fmt: skip
            return Outcome.FEATURE_LOST, message, er
        if not err <= self.max_err:  # also NaN
            return Outcome.DIVERGED, (f"non-finite features at frame {k}" if not math.isfinite(err) else
                                      f"feature error {err:.1f} px > {self.max_err:.1f} px"), er  # fmt: skip
        if dist > st.max_distance_m:
            return Outcome.DIVERGED, f"camera-target distance {dist:.3f} m > {st.max_distance_m:.3f} m", er
        if self.noisy:
            if not lost and (message := self._window_converged()):
                return Outcome.CONVERGED, message, er
        elif (
            not lost
            and err <= st.tol_px
            and et <= st.tol_translation_m
            and (er if er is not None else (er := _rotation_angle(self.Rg_T, wMc[:3, :3]))) <= st.tol_rotation_rad
            and self.controller.reference_ended(k)
        ):
            return (
                Outcome.CONVERGED,
                (f"error {err:.3f} px, {et * 1e3:.3f} mm, {math.degrees(er):.4f} deg at t = {k * dt:.2f} s"),
                er,
            )
        if k >= self.k_timeout:
            er = er if er is not None else _rotation_angle(self.Rg_T, wMc[:3, :3])
            return (
                Outcome.TIMEOUT,
                (
                    f"no convergence after {k * dt:.2f} s (error {err:.2f} px, {et * 1e3:.2f} mm, "
                    f"{math.degrees(er):.3f} deg)"
                ),
                er,
            )
        return None, "", er

    def _push(self, s: Array, wMc: Array, incomplete: bool) -> None:
        """Add the frame's feature error ``s - s*`` (N, 2) px and the camera's translation (3,) m and rotation
        vector (3,) rad w.r.t. the view pose to the convergence window; a frame with an unmeasured mark empties
        it (the window holds consecutive complete frames)."""
        we, wt, wr = self.win
        if incomplete:
            we.clear(), wt.clear(), wr.clear()
            return
        we.append(s - self.settings.s_goal)
        wt.append(self.Rv_T @ (wMc[:3, 3] - self.tv))
        wr.append(fast_matrix_to_rotvec(self.Rv_T @ wMc[:3, :3]))

    def _window_converged(self) -> str:
        """The convergence message if the windowed rule holds at this frame (:class:`ServoSettings`), else ""."""
        st = self.settings
        we, wt, wr = self.win
        if len(we) < st.window_frames or not self.controller.reference_ended(self.k):
            return ""
        e = np.mean(we, axis=0)
        err = math.sqrt(float(np.einsum("ij,ij->i", e, e).max()))
        if err > self.tol_img:
            return ""
        e_pose = np.concatenate((np.mean(wt, axis=0), np.mean(wr, axis=0)))
        et, er = float(np.linalg.norm(e_pose[:3])), float(np.linalg.norm(e_pose[3:]))
        pose = f"{et * 1e3:.3f} mm, {math.degrees(er):.4f} deg"
        if not (et <= st.tol_translation_m and er <= st.tol_rotation_rad):
            info = st.view_information
            if info is None:
                return ""
            d2 = float(e_pose @ info @ e_pose) / st.window_sigma_px() ** 2
            if not d2 <= POSE_BAND_CHI2:
                return ""
            pose += f" (indistinguishable under the noise: e^T J^T J e / sigma_e^2 = {d2:.1f} <= {POSE_BAND_CHI2:g})"
        return (f"mean error over {st.window_frames} frames {err:.3f} px (<= {self.tol_img:.3f} px at "
                f"{st.noise_px:.3g} px noise), {pose} from the pose the desired image implies at "
                f"t = {self.k * self.dt:.2f} s")  # fmt: skip

    def _control(
        self, obs: Any, s: Array, lost: bool
    ) -> tuple[Outcome | None, str, Array, dict[str, Any], Array, Array, float]:
        """The controller's twist on ``s``: (outcome it ends the run with or None, message, twist (6,), info,
        marks used (N,), the reference ``s*`` (N, 2) or NaN, the streamed tracking error (px) or NaN)."""
        controller, k = self.controller, self.k
        stamp = obs.frame  # the frame the features were measured at, when the plant stamps them
        T, info = controller.twist(s, k) if stamp is None else controller_twist(controller, s, k, stamp)
        if type(T) is not np.ndarray or T.dtype is not _F64:
            T = np.asarray(T, dtype=float)
        used = info.get("marks_used", self.all_marks)
        if "event" in info:
            self.events.append(dict(info["event"]))
            self.k_timeout = self.timeout_frame()  # a new reference (replan) has a new duration
        s_star, tracking_err = self.nan_s, math.nan
        ref = info.get("s_star_measured", info.get("s_star"))  # a stale measurement: its own frame's reference
        if ref is not None:
            s_star = ref
            if self.stream:
                ref_c = np.ascontiguousarray(ref, dtype=float).reshape(self.shape)
                tracking_err = math.sqrt(self.max_sq_dist(s, ref_c))
        outcome, message = None, ""
        if info.get("lost"):
            outcome, message = Outcome.FEATURE_LOST, f"{obs.lost}; {info['lost']}" if lost else str(info["lost"])
        elif T.shape != (6,) or not math.isfinite(sum(T.tolist())):
            why = info.get("failure", "")
            outcome, message = Outcome.DIVERGED, f"non-finite twist at frame {k}" + (f" ({why})" if why else "")
        return outcome, message, T, info, used, s_star, tracking_err

    def _actuate(self, T: Array) -> tuple[Any, Any, bool, Outcome | None, str]:
        """Apply ``T`` for one period: (joint positions, joint velocities, saturated, joint-limit outcome or
        None, its message)."""
        act = self.plant.apply_camera_twist(T)
        self.iterations += 1
        q, qd = act.joint_positions, act.joint_velocities  # made float arrays in _finish (stacked once)
        if self.n_joints is None:
            self.n_joints = len(q)
        if act.joint_limit is not None:
            return q, qd, bool(act.saturated), Outcome.JOINT_LIMIT, act.joint_limit
        return q, qd, bool(act.saturated), None, ""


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


def _columns(rows: list[Any]) -> list[list[Any]]:
    """The record's columns from the loop's rows (a frame's tuple, or a block of compiled frames,
    :mod:`vsplan.servo.compiled`, in frame order): per key of :data:`_RECORD_KEYS` a list of pieces, each a list of
    the frames' values (a run of tuples) or a block's stacked array (its lists for the record-only keys)."""
    if all(type(r) is tuple for r in rows):
        return [[list(col)] for col in zip(*rows, strict=True)]
    from vsplan.servo.compiled import block_columns

    cols: list[list[Any]] = [[] for _ in _RECORD_KEYS]
    run: list[tuple[Any, ...]] = []
    for r in [*rows, None]:
        if type(r) is tuple:
            run.append(r)
            continue
        if run:
            for col, values in zip(cols, zip(*run, strict=True), strict=True):
                col.append(list(values))
        run = []
        if r is not None:
            for col, piece in zip(cols, block_columns(r), strict=True):
                col.append(piece)
    return cols


def _stack(pieces: list[Any], nan_j: Array | None = None) -> Array:
    """One record column from its pieces (:func:`_columns`): lists through ``np.array`` (``None`` -> ``nan_j`` where
    given), arrays as they are, concatenated."""
    arrays = [
        (np.array([nan_j if v is None else v for v in p] if nan_j is not None else p) if type(p) is list else p)
        for p in pieces
    ]
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)


def _finish(
    rows: list[Any],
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
    rec = dict(zip(_RECORD_KEYS, _columns(rows), strict=True))
    late_keys = ("margin_px", "tracking_error_px", "rotation_error_rad")
    late = {key: [v for p in rec.pop(key) for v in p] for key in late_keys}
    joints = ("joint_positions", "joint_velocities")
    record: dict[str, Array] = {key: _stack(v, nan_j if key in joints else None) for key, v in rec.items()}
    for key in joints:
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
