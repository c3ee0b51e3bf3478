"""Image-based tracking of the planned image trajectories, Mezouar & Chaumette 2000, sec. 4 (Eq. 14-16).

The planned method without the repulsive potential is this same controller on a plan computed with
``repulsion=False``: there is no separate class.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from vsplan.camera import interaction_matrix
from vsplan.control.base import (
    FINAL_GAIN,
    TRACKING_GAIN,
    Array,
    NormalizedCamera,
    check_depths,
    check_positive,
    default_integral_gain,
    pinv_damped,
    pinv_full_rank,
)
from vsplan.control.depth_observer import PlaneDepthObserver
from vsplan.control.model_depths import ModelPlaneDepths
from vsplan.control.timing import PathLimits, TimedPath, smooth_path, time_path
from vsplan.errors import InvalidInputError
from vsplan.planning.result import PlanResult

#: Smallest singular value of the measured marks' ``L-hat``, relative to its largest, accepted as rank 6.
RANK_TOL = 1e-6

#: Frames of applied twists kept for the prediction of a time-stamped measurement (``twist(..., measured_at=)``):
#: 2 s at 25 Hz. A measurement older than that is moved forward by the twists still kept.
STAMP_HISTORY_FRAMES = 50

#: ``beta`` of :func:`integral_carry`: below this fraction of its peak feed-forward the carried integral may only
#: shrink (measured: 0.1-0.5 keep both the Fig. 7 case and the noisy wrong-normal scenes; see there).
CARRY_MIN_FRACTION = 0.25
#: The carry grows the integral (``rho > 1``) only while the integral term is at most this fraction of the
#: feed-forward, ``lambda_I |xi| <= kappa |f|``: a feed-forward error is a fraction of the feed-forward (0.11 median,
#: 0.24 max on the Fig. 7 case, 20 % errors); a larger integral holds something else (a push, a moving target, a
#: wrong plane) and is not amplified (:func:`integral_carry`).
CARRY_MAX_INTEGRAL_RATIO = 0.5


class CompiledLaw(NamedTuple):
    """The tracking law's arrays for a compiled closed loop (:func:`vsplan.servo._kernels.tracking_frames`).

    ``packed`` (K_end + 1, 8 N2 + 6) the frames' rows, ``carry`` (K_end + 1,) the carry factors, ``cst`` (24,) the
    constants, ``cc`` (7,) the gains (``lambda, lambda_I`` tracking and final, ``lambda_I`` and the ratio of the
    carry's rule, ``K_end``, the loop's frame of the law's frame 0), ``mode`` the depth source, ``w_k`` (3,) the
    observer's plane (its own array) or scratch, ``L_k`` (2N, 6) scratch, ``out_len`` the length of an output row
    (18 + 2N), ``P_obs`` (3, 3) the observer's covariance (its own array; unused without one).
    """

    packed: Array
    carry: Array
    cst: Array
    cc: Array
    mode: int
    w_k: Array
    L_k: Array
    out_len: int
    P_obs: Array


def integral_carry(ff: ArrayLike, min_fraction: float | None = None) -> Array:
    r"""Factors ``rho_k`` that carry the tracking law's integral from frame ``k`` to ``k + 1`` with the feed-forward.

    The integral term ``-lambda_I xi`` of :class:`TrajectoryTrackingIBVS` settles where it cancels the
    feed-forward's error. With a wrong model (``K_hat``, ``d*-hat``) that error is linear in the feed-forward,
    ``epsilon_k = M f_k`` (``f_k = L-hat^+ ds*/dt`` at frame ``k``, ``M`` unknown, 6x6, slowly varying along
    the path). The integral holds one vector, ``xi_k ~ M f_k / lambda_I``; the smallest matrix consistent with
    it, ``M-hat_k = lambda_I xi_k f_k^T / |f_k|^2``, predicts the integral of the next frame,

    .. math::

       \boldsymbol{\xi}_{k+1} = \rho_k \left(\boldsymbol{\xi}_k + \Delta t\, \mathbf{e}_k\right), \qquad
       \rho_k = \frac{\mathbf{f}_k^\top \mathbf{f}_{k+1}}{\lVert \mathbf{f}_k \rVert^2}
       \quad \text{where } \lVert \mathbf{f}_k \rVert \ge \beta \max_l \lVert \mathbf{f}_l \rVert,
       \qquad \rho_k = \min(1, \max(0, \rho_k)) \text{ elsewhere},

    so where the feed-forward grows or shrinks the integral follows it at once instead of integrating the
    change: a plain integral (``rho = 1``) lags a ramp of the feed-forward's error by ``~ M (df/dt) /
    lambda_I``, the carried one only has to learn the change of ``M``. When the reference comes to rest
    (``f -> 0``) the integral goes to 0 with it. ``rho_k = 1`` where ``f_k = 0`` and on the last frame.

    **The gate** ``beta`` (:data:`CARRY_MIN_FRACTION`). ``M-hat_k`` is a ratio: what the integral holds that is
    *not* the feed-forward's error (pixel noise, a wrong plane's error) is divided by ``|f_k|`` too, and near
    rest the product of the ``rho`` over the acceleration is ``|f_peak| / |f_1|``. Below ``beta`` of the
    feed-forward's peak the carry may only shrink the integral (``0 <= rho <= 1``), never grow it.

    **The integral's own size** (:data:`CARRY_MAX_INTEGRAL_RATIO`, applied frame by frame by the controller, as it
    depends on the state). A feed-forward error is a fraction of the feed-forward; after a push or a target move
    the integral holds the disturbance's correction instead, which a replanned reference's feed-forward, growing
    from rest, would grow with itself. So ``rho > 1`` is applied only while ``lambda_I |xi| <= 0.5 |f|``.
    Measured figures of both rules: docs/DESIGN.md, hazards.

    Parameters
    ----------
    ff : array_like, shape (K, 6)
        Feed-forward screw of every frame (m/s, rad/s).
    min_fraction : float, optional
        ``beta`` in [0, 1]; default :data:`CARRY_MIN_FRACTION`. 0: the ungated carry.

    Returns
    -------
    ndarray, shape (K,)
        ``rho_k`` (dimensionless).
    """
    beta = CARRY_MIN_FRACTION if min_fraction is None else float(min_fraction)
    if not 0.0 <= beta <= 1.0:
        raise InvalidInputError(f"min_fraction must be in [0, 1], got {min_fraction}")
    f = np.asarray(ff, dtype=float)
    rho = np.ones(f.shape[0])
    if f.shape[0] > 1:
        n2 = np.einsum("ij,ij->i", f[:-1], f[:-1])
        dots = np.einsum("ij,ij->i", f[:-1], f[1:])
        rho[:-1] = np.where(n2 > 0, dots / np.where(n2 > 0, n2, 1.0), 1.0)
        small = n2 < (beta * beta) * float(np.einsum("ij,ij->i", f, f).max())
        rho[:-1] = np.where(small, np.clip(rho[:-1], 0.0, 1.0), rho[:-1])
    return rho


def feedback_damping(noise_px: float, f_px: float, dt: float, lam_final: float, tol_m: float, tol_rad: float) -> Array:
    r"""The damping ``d`` (6,) of the tracking law's feedback inverse under pixel noise (``L-hat^+_d``, Eq. 14).

    .. math:: \mathbf{d} = \sigma_x^2\, \frac{\lambda_f \Delta t}{2}
              \left(\frac{1}{\tau_t^2} \mathbf{1}_3, \frac{1}{\tau_r^2} \mathbf{1}_3\right), \qquad
              \sigma_x = \sigma / f

    ``(L^T L + diag(d))^-1 L^T e`` is the estimate of the pose error from ``e = L delta + noise`` under a prior
    of the pose tolerance (``tau_t`` m, ``tau_r`` rad per component) with the noise ``sigma_x`` (normalized) of
    the error averaged over the final loop's memory (``2 / (lambda_f dt)`` frames). Directions whose pose error
    of a tolerance's size the noise hides are corrected proportionally less. Why: on a small target ``L-hat``
    has singular values ~1e-3 of its largest (``t_x / w_y``, ``t_y / w_x``), so ``L-hat^+`` turns pixel noise
    into large twists along them; the true image moves under them by what a wrong ``K_hat`` leaves of ``L``
    (``||L L-hat^+|| = 47`` on broad_targets_noise_20pct trial 149, 1.0 with the true ``K``), and that image noise
    kept the error at 2-5 px (docs/DESIGN.md, hazards). Zero without noise.

    Parameters
    ----------
    noise_px : float
        Pixel noise per coordinate (px, the taught one), >= 0.
    f_px : float
        Focal length of ``K_hat`` (px).
    dt, lam_final : float
        Control period (s) and final gain (1/s).
    tol_m, tol_rad : float
        The convergence tolerance in translation (m) and rotation (rad).
    """
    sigma = float(noise_px) / float(f_px)
    w = sigma * sigma * float(lam_final) * float(dt) / 2.0
    return np.array([w / tol_m**2] * 3 + [w / tol_rad**2] * 3)


class TrajectoryTrackingIBVS:
    r"""Track planned image trajectories ``s*(t)`` with the task function of Eq. (14)-(16), plus integral action.

    **The paper's law** (sec. 4). With the task function ``e = L-hat^+ (s(t) - s*(t))`` (Eq. 14) and
    ``T = -lambda e - de/dt`` (Eq. 15) with ``de/dt = -L-hat^+ ds*/dt`` (Eq. 16), discretized:
    ``T = -lambda L-hat^+ (s_k - s*_k) + L-hat^+ ds*_k/dt``. ``L-hat = L(s*_k, Z*_k)`` (Eq. 4) at the *current
    desired* point (known target: the planned depths; planar target: ``Z*_k = rho_k d*-hat``, Eq. 8-9); pixels
    are normalized with ``K_hat``. With ``L L-hat^+ = I + Delta`` (a wrong model) the error obeys
    ``de/dt = -lambda (I + Delta) e + Delta L-hat^+ ds*/dt``: the proportional law lags by
    ``~ Delta L-hat^+ ds*/dt / lambda``, proportional to the reference speed and the calibration error.

    **Integral action** (``integral_gain = lambda_I > 0``):

    .. math::

       \mathbf{T} = -\lambda\, \mathbf{e} - \lambda_I \boldsymbol{\xi}
           + \widehat{\mathbf{L}}^+ \frac{\partial \mathbf{s}^*}{\partial t}, \qquad
       \boldsymbol{\xi}_{k+1} = \rho_k (\boldsymbol{\xi}_k + \Delta t\, \mathbf{e}_k)

    absorbs a constant or slowly varying feed-forward error; what is left is driven by its rate of change
    (which the time law bounds). The integral acts on ``e``, i.e. only in the 6 directions the camera can move,
    so the part of ``s - s*`` no motion removes (the H1 floor) cannot wind it up. ``rho_k`` carries it along
    with the feed-forward (:func:`integral_carry`: the feed-forward's error is linear in it), gated near rest
    and never growing an integral term beyond :data:`CARRY_MAX_INTEGRAL_RATIO` of the feed-forward; ``rho = 1``
    is the plain integral. Once the reference has ended the integral is reset and servoing continues on the
    constant final reference with ``lam_final``, no feed-forward (sec. 5) and the integral gain scaled by
    ``(lam_final / lam)^2`` (the same damping ratio), which removes a constant actuation bias.

    **Time parameterisation** (the paper leaves it open): ``limits`` (the plan smoothed and timed from rest to
    rest within image and camera speed and acceleration limits, :mod:`vsplan.control.timing`) or ``plan_dt``
    (the raw plan, one sample every ``plan_dt`` seconds, linearly interpolated; default ``dt``).

    **Depths of the feedback.** ``depth_observer``: ``L-hat_k = L(s*_k, Z-hat_k)`` with the plane's depths
    observed from the image motion (:class:`~vsplan.control.depth_observer.PlaneDepthObserver`); ``model_points``:
    the depths of a known planar target measured in each image
    (:class:`~vsplan.control.model_depths.ModelPlaneDepths`). The feed-forward keeps the plan's
    ``L(s*_k, Z*_k)``: it is the plan's camera velocity.

    **Under pixel noise** the feedback's ``L-hat^+`` is damped (``damping``, :func:`feedback_damping`).

    **Partial occlusion.** Marks given as NaN are left out of Eq. (14) while the measured ones give ``L-hat``
    rank 6 (three points in general position); otherwise the twist is NaN and ``info["lost"]`` says why.
    **Time-stamped measurements**: see :meth:`twist`.

    The reference at every control frame ``0 .. K_end``, ``L-hat^+`` (normal equations,
    :func:`vsplan.control.base.pinv_full_rank`) and the feed-forward are computed once at construction; the
    common frame is compiled (:func:`vsplan.control._kernels.tracking_frame`). Measured figures (Fig. 7's lag,
    the carry's rules): docs/DESIGN.md, hazards.

    Attributes
    ----------
    K_end : int
        Control frame at which the reference reaches its last sample.
    duration_s : float
        ``K_end * dt``: how long the reference lasts (s).
    s_ref : ndarray, shape (K_end + 1, N, 2)
        The reference at every control frame (px).
    Z_ref : ndarray, shape (K_end + 1, N)
        Its depths (m).
    timed : TimedPath or None
        The smoothed, timed plan (time-law mode).
    """

    def __init__(
        self,
        s_star: ArrayLike,
        Z_star: ArrayLike,
        K_hat: ArrayLike,
        dt: float,
        lam: float = TRACKING_GAIN,
        lam_final: float = FINAL_GAIN,
        feedforward: bool | str = True,
        plan_dt: float | None = None,
        max_speed_px_s: float | None = None,
        limits: PathLimits | None = None,
        gMk: ArrayLike | None = None,
        integral_gain: float | None = None,
        depth_observer: bool = False,
        model_points: ArrayLike | None = None,
        integral_follows_feedforward: bool | None = None,
        noise_px: float = 0.0,
        damping: ArrayLike | None = None,
    ) -> None:
        r"""Precompute the reference, ``L-hat^+`` and the feed-forward of every control frame.

        Parameters
        ----------
        s_star : array_like, shape (steps, N, 2)
            Planned image points ``s*_k`` (px, ``PlanResult.features``), ``N >= 3``.
        Z_star : array_like, shape (steps, N)
            Depths of ``L-hat`` (m): ``Z*_k`` or ``rho_k d*-hat`` (``PlanResult.reference_depths``).
        K_hat : array_like, shape (3, 3)
            Estimated intrinsics (px), used to normalize ``s`` and ``s*``.
        dt : float
            Control period (s); also the ``Delta t`` of the feed-forward difference.
        lam, lam_final : float
            Gain ``lambda`` while tracking, and on the constant final reference (1/s).
        feedforward : {"backward", "forward", "none"} or bool
            ``L-hat^+ ds*/dt`` estimated by ``(s*_k - s*_{k-1}) / dt`` (``"backward"`` or True, the paper's),
            ``(s*_{k+1} - s*_k) / dt`` (``"forward"``: the motion over the period the twist is applied), or none.
        plan_dt : float, optional
            Seconds per raw plan sample. Default ``dt`` when no ``limits`` are given.
        max_speed_px_s : float, optional
            Shorthand for ``limits = PathLimits(max_speed_px_s)``.
        limits : PathLimits, optional
            Time law of the smoothed plan. Exclusive with ``plan_dt`` and ``max_speed_px_s``.
        gMk : array_like, shape (steps, 4, 4), optional
            Planned camera poses (``PlanResult.gMk``), for the camera speed limits.
        integral_gain : float or None
            ``lambda_I`` (1/s^2), >= 0; 0 is the paper's proportional law; None:
            :func:`~vsplan.control.base.default_integral_gain` of ``lam``.
        depth_observer : bool
            True: the feedback's ``L-hat_k = L(s*_k, Z-hat_k)`` with ``1 / Z-hat_kj = x-bar*_kj^T w-hat_k``, the
            plane observed online (:class:`~vsplan.control.depth_observer.PlaneDepthObserver`); the plan's depths
            on the first frame (no motion yet) and where the estimate puts a point behind the camera.
        model_points : array_like, shape (N, 3), optional
            A known planar target's model (m): the feedback's depths measured in the current image
            (:class:`~vsplan.control.model_depths.ModelPlaneDepths`; the plan's where a mark is not measured).
            Exclusive with ``depth_observer``.
        noise_px : float
            The measurements' pixel noise (px, per coordinate; the taught one): measured model depths that it
            leaves undetermined are not used (:meth:`~vsplan.control.model_depths.ModelPlaneDepths.determined`).
        integral_follows_feedforward : bool or None
            True: the carried integral (:func:`integral_carry`); False: the plain one. None: True with a time
            law, False with ``plan_dt``, whose raw feed-forward keeps the barrier's zig-zag, which ``rho`` would
            follow frame by frame and inject into the twist.
        damping : array_like, shape (6,), optional
            The feedback's ``L-hat^+`` damped, ``(L^T L + diag(d))^-1 L^T`` (:func:`feedback_damping`; the
            feed-forward keeps ``L-hat^+``). None or 0: the paper's ``L-hat^+``.

        Raises
        ------
        InvalidInputError
            Shapes, non-finite values, gains, or exclusive options given together.
        """
        s_star, Z_star = self._check_path(s_star, Z_star)
        self.damping = np.zeros(6) if damping is None else np.asarray(damping, dtype=float).reshape(6)
        if not np.all(np.isfinite(self.damping) & (self.damping >= 0)):
            raise InvalidInputError(f"damping must be finite and >= 0, got {damping}")
        self._set_gains(dt, lam, lam_final, integral_gain, feedforward)
        self._set_time_law(plan_dt, max_speed_px_s, limits)
        self._norm = NormalizedCamera(K_hat)
        self.K_hat = self._norm.K_hat
        self.n_points = int(s_star.shape[1])
        self._resample(s_star, Z_star, gMk)
        self._precompute_frames(integral_follows_feedforward)
        self._set_depths(depth_observer, model_points, noise_px)
        self._init_state()
        self._setup_kernel()

    @staticmethod
    def _check_path(s_star: ArrayLike, Z_star: ArrayLike) -> tuple[Array, Array]:
        """``s_star`` (steps, N, 2) and ``Z_star`` (steps, N) as float arrays, checked (N >= 3, finite)."""
        s_star = np.asarray(s_star, dtype=float)
        if s_star.ndim != 3 or s_star.shape[2] != 2 or s_star.shape[0] < 1:
            raise InvalidInputError(f"s_star must have shape (steps, N, 2), got {s_star.shape}")
        if s_star.shape[1] < 3:
            raise InvalidInputError(f"s_star: need at least 3 points for a rank-6 L, got {s_star.shape[1]}")
        if not np.all(np.isfinite(s_star)):
            raise InvalidInputError("s_star contains NaN or inf")
        return s_star, check_depths(Z_star, "Z_star", s_star.shape[:2])

    def _set_gains(self, dt: float, lam: float, lam_final: float, integral_gain: float | None,
                   feedforward: bool | str) -> None:  # fmt: skip
        """The period, the gains and the feed-forward's difference, checked."""
        self.dt = check_positive(dt, "dt")
        self.lam = check_positive(lam, "lam")
        self.lam_final = check_positive(lam_final, "lam_final")
        self.integral_gain = default_integral_gain(self.lam) if integral_gain is None else float(integral_gain)
        if not (math.isfinite(self.integral_gain) and self.integral_gain >= 0):
            raise InvalidInputError(f"integral_gain must be finite and >= 0, got {integral_gain}")
        if feedforward is True:
            feedforward = "backward"
        elif feedforward is False:
            feedforward = "none"
        if feedforward not in ("backward", "forward", "none"):
            raise InvalidInputError(f"feedforward must be 'backward', 'forward' or 'none', got {feedforward!r}")
        self.feedforward = str(feedforward)

    def _set_time_law(self, plan_dt: float | None, max_speed_px_s: float | None, limits: PathLimits | None) -> None:
        """One of ``plan_dt``, ``max_speed_px_s`` (a pixel speed limit) or ``limits``."""
        if sum(x is not None for x in (plan_dt, max_speed_px_s, limits)) > 1:
            raise InvalidInputError("give one of plan_dt, max_speed_px_s or limits")
        if max_speed_px_s is not None:
            limits = PathLimits(check_positive(max_speed_px_s, "max_speed_px_s"))
        self.limits = limits
        self.max_speed_px_s = None if limits is None else limits.max_speed_px_s
        self.plan_dt = self.dt if plan_dt is None else check_positive(plan_dt, "plan_dt")

    def _resample(self, s_star: Array, Z_star: Array, gMk: ArrayLike | None) -> None:
        """The reference ``s_ref``, ``Z_ref`` at every control frame ``0 .. K_end``: the smoothed, timed plan of
        the time law, or the raw plan at ``plan_dt`` per sample (linearly interpolated)."""
        limits = self.limits
        self.timed: TimedPath | None = None
        if limits is not None:
            self.timed = time_path(smooth_path(s_star, Z_star, gMk), limits)
            s_path, Z_path = self.timed.path.features, self.timed.path.depths
            k_end = math.ceil(self.timed.duration_s / self.dt - 1e-9)
            u = self.timed.sample_index(np.arange(k_end + 1) * self.dt)
        else:
            s_path, Z_path = s_star, Z_star
            u = self._sample_parameter(s_star.shape[0])
        self.K_end = int(u.shape[0] - 1)
        self.duration_s = self.K_end * self.dt
        self.ref_index = u
        last = s_path.shape[0] - 1
        i0 = np.minimum(np.floor(u).astype(int), last)
        i1 = np.minimum(i0 + 1, last)
        f = (u - i0)[:, None, None]
        self.s_ref = (1.0 - f) * s_path[i0] + f * s_path[i1]
        self.Z_ref = (1.0 - f[:, :, 0]) * Z_path[i0] + f[:, :, 0] * Z_path[i1]
        if limits is None and self.plan_dt == self.dt:
            self.s_ref = s_star.copy()  # exact samples, no interpolation round-off
            self.Z_ref = Z_star.copy()

    def _precompute_frames(self, integral_follows_feedforward: bool | None) -> None:
        """``L-hat_k`` (Eq. 4), its pseudo-inverse, the feed-forward ``L-hat^+ ds*/dt`` (Eq. 16) and the carry
        factors of every control frame."""
        # L-hat = L(s*_k, Z*_k) (Eq. 4) and its pseudo-inverse at every control frame.
        n_frames, n = self.s_ref.shape[0], self.n_points
        self.x_ref = self._norm(self.s_ref.reshape(-1, 2)).reshape(n_frames, n, 2)
        L = interaction_matrix(self.x_ref.reshape(-1, 2), self.Z_ref.reshape(-1)).reshape(n_frames, 2 * n, 6)
        self.L = L  # (frames, 2N, 6)
        self.L_pinv = pinv_full_rank(L)  # (frames, 6, 2N)
        # Feed-forward L-hat^+ (s*_k - s*_{k-1}) / dt with s*_{-1} = s*_0 (Eq. 16 discretized), or the
        # forward difference (s*_{k+1} - s*_k) / dt with s*_{K_end+1} = s*_{K_end}; zero for "none".
        ds = np.zeros((n_frames, 2 * n))
        diff = (self.x_ref[1:] - self.x_ref[:-1]).reshape(n_frames - 1, 2 * n) / self.dt
        if self.feedforward == "backward":
            ds[1:] = diff
        elif self.feedforward == "forward":
            ds[:-1] = diff
        self.ff = np.einsum("kij,kj->ki", self.L_pinv, ds)
        # the carry needs a smooth feed-forward: the time law's smoothed path, not the raw plan of plan_dt
        self.integral_follows_feedforward = (self.timed is not None if integral_follows_feedforward is None
                                             else bool(integral_follows_feedforward))  # fmt: skip
        self.integral_carry = integral_carry(self.ff) if self.integral_follows_feedforward else np.ones(n_frames)
        self.L_pinv = np.ascontiguousarray(self.L_pinv)
        self.ff = np.ascontiguousarray(self.ff)
        #: the feedback's inverse of every frame (6, 2N): ``L-hat^+`` damped by ``damping`` (the same array undamped)
        self.P_fb = self.L_pinv if not np.any(self.damping) else np.ascontiguousarray(pinv_damped(L, self.damping))

    def _set_depths(self, depth_observer: bool, model_points: ArrayLike | None, noise_px: float) -> None:
        """The feedback's depths: the plane observer, the model measured in the image, or the plan's."""
        if depth_observer and model_points is not None:
            raise InvalidInputError("give depth_observer or model_points, not both")
        self.observer = (PlaneDepthObserver(self.x_ref[0], self.Z_ref[0], self.dt, float(self.K_hat[0, 0]))
                         if depth_observer else None)  # fmt: skip
        self.model_depths = None if model_points is None else ModelPlaneDepths(model_points, self.K_hat, noise_px)
        if self.model_depths is not None and len(self.model_depths.ab) != self.n_points:
            raise InvalidInputError(f"model_points has {len(self.model_depths.ab)} marks, the plan {self.n_points}")

    def _init_state(self) -> None:
        """The integral, the stamped-measurement history and the per-frame constants of :meth:`twist`."""
        self._x_prev: Array | None = None
        self._T_prev: Array | None = None
        self._flat_ref = self.x_ref.reshape(self.x_ref.shape[0], 2 * self.n_points)
        self._all_marks = np.ones(self.n_points, dtype=bool)
        self._all_marks.flags.writeable = False  # shared by the frames' info["marks_used"]
        self._xi = np.zeros(6)
        self._final = False
        # the gains as 0-d arrays for twist(): an array times a 0-d array is the same product as times a float, at
        # two thirds of numpy's call cost (no scalar conversion)
        self._lam0, self._dt0, self._gi0 = np.array(self.lam), np.array(self.dt), np.array(-self.integral_gain)
        # final phase: -lam_final, and -lambda_I (lam_final / lam)^2 (the same damping ratio)
        self._lf0 = np.array(-self.lam_final)
        self._gf0 = np.array(-(self.integral_gain * (self.lam_final / self.lam) ** 2))
        # time-stamped measurements: (frame, twist, dt L-hat_k T) of the frames applied, newest last
        self._applied: deque[tuple[int, Array, Array]] = deque(maxlen=STAMP_HISTORY_FRAMES)
        self._stamp: int | None = None  # frame of the measurement last given (stamped mode)

    def _setup_kernel(self) -> None:
        """The compiled frame (:func:`vsplan.control._kernels.tracking_frame`, with the depth observer
        :func:`~vsplan.control._kernels.observed_tracking_frame`) and its constant arguments: used by :meth:`twist`
        for a frame measured when it is given, every mark measured (four marks for the measured model depths).
        ``_step = None`` turns it off (every frame then takes the numpy reference path)."""
        from vsplan.control import _kernels  # numba: imported with the first tracking law

        self._kernels = _kernels
        n = self.n_points
        ab, K_inv = np.zeros((4, 2)), np.eye(3)  # placeholders when not measured in the image
        q = r = 0.0
        self._w_k = np.zeros(3)
        self._depth_mode = _kernels.PLAN_DEPTHS
        self._step = _kernels.tracking_frame
        self._observed_step = _kernels.observed_tracking_frame
        if self.observer is not None:
            self._depth_mode = _kernels.PLANE_DEPTHS
            q, r = self.observer.q, self.observer.r
        elif self.model_depths is not None:
            if n == 4:
                self._depth_mode = _kernels.MODEL_DEPTHS
                ab, K_inv = self.model_depths.ab, self.model_depths.K_hat_inv
            else:  # the least-squares homography of N > 4 marks has no compiled counterpart
                self._step = None
        self._cst = _kernels.pack_constants(self._norm._pp, self._norm._inv_f, ab, K_inv, self.dt, q, r, self.damping)
        # one packed row per frame (x*_k, L-hat_k^+, feed-forward, x*_k as points: the same floats), then what the
        # frame's info needs, and the carry factor
        packed = _kernels.pack_frame_rows(self._flat_ref, self.P_fb, self.ff, self.x_ref)
        self._packed = packed
        self._packed_rows = list(zip(packed, self.ff, self.s_ref, self.ref_index.tolist(), self.integral_carry.tolist(),
                                     strict=True))  # fmt: skip
        self._out_len = 18 + 2 * n
        self._L_k = np.empty((2 * n, 6))  # the kernel's measured-depth L-hat_k (scratch, read at once)
        self._gain_final = self.integral_gain * (self.lam_final / self.lam) ** 2
        self._zero6 = np.zeros(6)
        self._zero6.flags.writeable = False
        self._xi_zero = np.zeros(6)  # the integral after its reset, as the kernel's input (never written)
        self._zero_T = np.zeros(6)  # the kernel's T_prev when the observer is not corrected (not read)

    @functools.cached_property
    def _rows(self) -> list[tuple[Array, Array, Array, Array, float, Array, float]]:
        """Per-frame rows of the reference path (:meth:`twist` where the compiled frame does not apply), as lists of
        views (indexing a list is cheaper than slicing the stacked arrays per call); built on first use."""
        return list(zip(self._flat_ref, self.P_fb, self.ff, self.s_ref, self.ref_index.tolist(), self.L,
                        self.integral_carry.tolist(), strict=True))  # fmt: skip

    @classmethod
    def from_plan(
        cls,
        plan: PlanResult,
        K_hat: ArrayLike,
        dt: float,
        d_star_hat: float | None = None,
        allow_unconverged: bool = False,
        **kwargs: Any,
    ) -> TrajectoryTrackingIBVS:
        """Build from a :class:`~vsplan.planning.result.PlanResult`.

        Parameters
        ----------
        plan : PlanResult
            ``plan.features`` are the ``s*_k``; ``plan.reference_depths(d_star_hat)`` the depths of ``L-hat``.
        K_hat : array_like, shape (3, 3)
            Estimated intrinsics of the servo.
        dt : float
            Control period (s).
        d_star_hat : float, optional
            Estimate of ``d*`` (m), required for a planar-target plan.
        allow_unconverged : bool
            A plan that did not reach the goal (local minimum, iteration cap, ...) is refused unless True.
        **kwargs
            Passed to the constructor (``lam``, ``lam_final``, ``feedforward``, ``plan_dt``,
            ``max_speed_px_s``, ``limits``, ``integral_gain``, ``integral_follows_feedforward``, ...); ``gMk``
            defaults to ``plan.gMk`` in time-law mode.

        Raises
        ------
        InvalidInputError
            If the plan did not converge (and ``allow_unconverged`` is False), or a planar plan has no
            ``d_star_hat``.
        """
        if not plan.converged and not allow_unconverged:
            raise InvalidInputError(f"plan did not converge (status {plan.status}): {plan.message}")
        try:
            Z = plan.reference_depths(d_star_hat)
        except ValueError as exc:
            raise InvalidInputError(str(exc)) from exc
        if kwargs.get("limits") is not None or kwargs.get("max_speed_px_s") is not None:
            kwargs.setdefault("gMk", plan.gMk)
        return cls(plan.features, Z, K_hat, dt, **kwargs)

    def _sample_parameter(self, steps: int) -> Array:
        """Fractional plan index ``u_k`` at every control frame ``k = 0 .. K_end`` at ``plan_dt`` per sample."""
        if steps == 1:
            return np.zeros(1)
        ratio = self.dt / self.plan_dt
        k_end = math.ceil((steps - 1) / ratio - 1e-9)
        return np.minimum(np.arange(k_end + 1) * ratio, steps - 1.0)

    def reset(self) -> None:
        """Clear the integral of the error (the reference itself is indexed by the frame number)."""
        self._xi = np.zeros(6)
        self._final = False
        self._x_prev = self._T_prev = None
        self._applied.clear()
        self._stamp = None
        if self.observer is not None:
            self.observer.reset()

    #: :func:`vsplan.servo.loop.run_servo` may pass NaN rows for marks not measured (partial occlusion).
    accepts_partial = True
    #: :func:`vsplan.servo.loop.run_servo` passes ``measured_at`` when the plant stamps its observations.
    accepts_stamps = True

    def reference_ended(self, k: int) -> bool:
        """True from the frame where the reference reaches its last sample (``k >= K_end``)."""
        return k >= self.K_end

    def twist(self, s: Array, k: int, measured_at: int | None = None) -> tuple[Array, dict[str, Any]]:
        r"""Camera screw at frame ``k`` (discretized Eq. 15-16).

        **Time-stamped measurements** (``measured_at``). A measurement taken at frame ``m < k`` (a dropped frame
        re-delivers the last one; a latency delivers an older one) is first moved forward by the image motion that
        the twists applied at frames ``m .. k-1`` cause in the model of the law,

        .. math:: \hat{\mathbf{x}}_k = \mathbf{x}_m + \Delta t \sum_{j=m}^{k-1} \widehat{\mathbf{L}}_j \mathbf{T}_j

        (normalized coordinates, ``L-hat_j`` the interaction matrix the law used at frame ``j``, Eq. 4), and
        Eq. (14) is evaluated on ``x-hat_k - x*_k``: compared with the moving reference, a stale measurement reads
        the reference's motion as tracking error. The depth observer is corrected only by measurements of
        consecutive frames. Without ``measured_at`` every measurement is taken to be of frame ``k``.

        Parameters
        ----------
        s : ndarray, shape (N, 2)
            Measured points (px); NaN rows for marks not measured.
        k : int
            Control frame (time ``k * dt``).
        measured_at : int, optional
            Frame at which ``s`` was measured (``<= k``); None: at ``k``.

        Returns
        -------
        T : ndarray, shape (6,)
            ``(v, w)`` in the camera frame (m/s, rad/s).
        info : dict
            ``phase`` ("track" up to ``K_end``, then "final"), ``s_star`` (N, 2) px, ``marks_used`` (N,) bool,
            ``error`` (2N,) the normalized error ``x - x*_k``, ``lambda``, ``ref_index`` (fractional plan index),
            ``feedforward`` (6,) added, ``integral`` (6,) the term ``-lambda_I xi`` added; with ``measured_at < k``
            also ``s_predicted`` (N, 2) px, the measurement moved forward to frame ``k``, and ``s_star_measured``
            (N, 2) px, the reference of the frame it was measured at (what the loop's tracking error uses).
        """
        tracking = k <= self.K_end
        kk = k if tracking else self.K_end
        compiled = self._observe_frame(s, k, kk, tracking, measured_at)
        if compiled is not None:
            return compiled
        flat_ref, P, ff, s_ref, ref_index, Lk, carry = self._rows[kk]
        Lk, P = self._feedback_matrix(s, k, kk, Lk, P)
        x = self._norm.flat(s)
        moved = None
        if measured_at is not None:
            self._stamp = measured_at
            if measured_at < k:
                moved = self._motion_since(int(measured_at))
                x = x + moved
        e = x - flat_ref
        task, used, lost = self._task(e, P, Lk)
        phase = "track" if tracking else "final"
        if task is None:
            return np.full(6, np.nan), {"phase": phase, "s_star": s_ref, "marks_used": used, "lost": lost}
        T, lam, ff, integral = self._law(task, ff, carry, tracking, k)
        info = {"phase": phase, "s_star": s_ref, "error": e, "lambda": lam, "ref_index": ref_index,
                "feedforward": ff, "integral": integral, "marks_used": used}  # fmt: skip
        if moved is not None:
            info["s_predicted"] = s + moved.reshape(-1, 2) @ self.K_hat[:2, :2].T
            info["s_star_measured"] = self.s_ref[min(int(measured_at), self.K_end)]  # type: ignore[arg-type]
        if self.observer is not None:
            self._T_prev = T if math.isfinite(T.dot(T)) else None
        if measured_at is not None and math.isfinite(T.dot(T)):
            self._applied.append((k, T, self.dt * Lk.dot(T)))
        return T, info

    def _observe_frame(self, s: Array, k: int, kk: int, tracking: bool,
                       measured_at: int | None) -> tuple[Array, dict[str, Any]] | None:  # fmt: skip
        """The depth observer's correction with ``s`` and, where it applies (a frame measured when it is given), the
        compiled frame's ``(T, info)``; None where :meth:`twist`'s reference path computes the frame."""
        stamped = measured_at is not None
        observed = self.observer is None  # whether the observer has seen s (none to update)
        if not stamped and self._step is not None:  # the common frame, compiled (the observer's update with it)
            compiled = self._compiled_twist(s, k, kk, tracking, False)
            if type(compiled) is tuple:
                return compiled
            observed = observed or compiled
        if stamped:
            if measured_at > k:  # type: ignore[operator]
                raise InvalidInputError(f"measured_at = {measured_at} is after the control frame k = {k}")
            fresh = measured_at != self._stamp
        if not observed:
            if stamped:
                self._observe_stamped(s, int(measured_at), fresh)  # type: ignore[arg-type]
            else:
                self._observe(s)
        if self._step is not None and stamped and measured_at == k:  # nothing to predict: the compiled frame
            compiled = self._compiled_twist(s, k, kk, tracking, True)
            if type(compiled) is tuple:
                return compiled
        return None

    def _feedback_matrix(self, s: Array, k: int, kk: int, Lk: Array, P: Array) -> tuple[Array, Array]:
        """The feedback's ``L-hat_k = L(s*_k, Z-hat)`` (2N, 6) and its pseudo-inverse: the observer's depths (none
        before any motion, ``k = 0``) or the ones measured in the image ``s`` (a stale one's: its frame's); the
        plan's ``Lk``, ``P`` where there are none. The feed-forward stays the plan's."""
        Z = None
        if self.observer is not None:
            if k > 0:
                Z = self.observer.depths(self.x_ref[kk])
        elif self.model_depths is not None:
            Z = self.model_depths.depths(s)
        if Z is not None:
            Lk = interaction_matrix(self.x_ref[kk], Z)
            P = pinv_damped(Lk, self.damping)
        return Lk, P

    def _task(self, e: Array, P: Array, Lk: Array) -> tuple[Array | None, Array, str | None]:
        """Eq. (14) ``L-hat^+ e`` (6,), the marks used (N,) bool, and None; on a partial occlusion on the measured
        marks while their ``L-hat`` keeps rank 6, else ``(None, used, why)``."""
        if math.isfinite(e.dot(e)):  # every mark measured (one dot product: NaN and inf propagate)
            used, full = self._all_marks, True
        else:
            used = np.isfinite(e).reshape(-1, 2).all(axis=1)
            full = bool(used.all())
        if full:
            return P.dot(e), used, None  # ndarray.dot: the same product as @, at a third of the call cost
        rows = np.repeat(used, 2)
        Lv = Lk[rows]
        sv = np.linalg.svd(Lv, compute_uv=False) if Lv.shape[0] >= 6 else np.zeros(1)
        if sv.size < 6 or sv[-1] < RANK_TOL * sv[0]:
            missing = ", ".join(str(j) for j in np.flatnonzero(~used))
            return None, used, (f"marks {missing} not measured: the {int(used.sum())} measured marks do not give "
                                f"a rank-6 interaction matrix")  # fmt: skip
        return pinv_damped(Lv, self.damping) @ e[rows], used, None

    def _law(self, task: Array, ff: Array, carry: float, tracking: bool, k: int) -> tuple[Array, float, Array, Array]:
        """``T`` (6,) of Eq. (15) with the integral, and the integral's update: while tracking
        ``T = ff - lambda e - lambda_I xi`` (the integral carried, :func:`integral_carry`); after the reference's end
        the final phase's (the integral restarted at 0). Returns ``(T, lambda, feed-forward, integral term)``."""
        integral = self._gi0 * self._xi  # -lambda_I xi
        if tracking:
            T = ff - self._lam0 * task
            T += integral
            carry = self._carry_allowed(carry, self._xi, ff)
            self._xi = (self._xi + self._dt0 * task) * carry  # carried along with the feed-forward (integral_carry)
            return T, self.lam, ff, integral
        if k == self.K_end + 1 or not self._final:
            self._xi = np.zeros(6)  # the feed-forward error it absorbed has ended with the reference
            self._final = True
        integral = self._gf0 * self._xi
        T = self._lf0 * task + integral
        self._xi = self._xi + self._dt0 * task
        return T, self.lam_final, np.zeros(6), integral

    def _compiled_twist(
        self, s: Array, k: int, kk: int, tracking: bool, stamped: bool
    ) -> tuple[Array, dict[str, Any]] | bool:
        """:meth:`twist` of a frame measured at ``k`` by :func:`vsplan.control._kernels.tracking_frame` (the same law
        and depths, to rounding). Unstamped, with the depth observer, :func:`~vsplan.control._kernels.
        observed_tracking_frame` first corrects the observer as :meth:`_observe` does (the same arithmetic);
        stamped, :meth:`_observe_stamped` has done it. Returns ``(T, info)``, or, where the kernel leaves the frame
        to the reference path (a mark not measured, the measured depths' normal matrix singular), whether the
        observer has seen ``s`` (True also without an observer)."""
        blk, ff, s_ref, ref_index, carry = self._packed_rows[kk]
        mode = self._depth_mode
        reset = not tracking and (k == self.K_end + 1 or not self._final)
        # the feed-forward error the integral absorbed has ended with the reference: the integral restarts at 0
        xi = self._xi_zero if reset else self._xi
        lam, gain = (self.lam, self.integral_gain) if tracking else (self.lam_final, self._gain_final)
        if carry > 1.0 and tracking:
            carry = self._carry_allowed(carry, xi, ff)
        out = np.empty(self._out_len)
        obs = self.observer
        if obs is None:
            if mode == self._kernels.MODEL_DEPTHS and not self.model_depths.determined(s):  # type: ignore[union-attr]
                mode = self._kernels.PLAN_DEPTHS  # the noise leaves the measured depths undetermined: the plan's
            used = self._step(s, blk, self._cst, xi, self._w_k, self._L_k, out, lam, gain, carry, tracking, mode)
            if used < 0:
                return True
        else:
            if k == 0:  # no motion yet: the plan's depths
                mode = self._kernels.PLAN_DEPTHS
            if stamped:  # the observer has seen s (_observe_stamped); nothing to correct here
                used = self._step(s, blk, self._cst, xi, obs.w, self._L_k, out, lam, gain, carry, tracking, mode)
                if used < 0:
                    return True
            else:
                used = self._observed_frame(s, blk, xi, out, lam, gain, carry, tracking, mode)
                if used == self._kernels.NOT_OBSERVED:
                    return False
                if used < 0:
                    return True
        if reset:
            self._final = True
        T = out[:6]
        self._xi = out[12:18]  # carried with the feed-forward in the kernel (integral_carry)
        info = {
            "phase": "track" if tracking else "final",
            "s_star": s_ref,
            "error": out[18:],
            "lambda": lam,
            "ref_index": ref_index,
            "feedforward": ff if tracking else self._zero6,
            "integral": out[6:12],
            "marks_used": self._all_marks,
        }
        if obs is not None:
            self._T_prev = T if math.isfinite(T.dot(T)) else None
        if stamped:
            self._stamp = k
            if math.isfinite(T.dot(T)):
                Lk = self._rows[kk][5]
                self._applied.append((k, T, self.dt * (Lk if used == self._kernels.PLAN_DEPTHS else self._L_k).dot(T)))
        return T, info

    def _observed_frame(self, s: Array, blk: Array, xi: Array, out: Array, lam: float, gain: float, carry: float,
                        tracking: bool, mode: int) -> int:  # fmt: skip
        """:func:`vsplan.control._kernels.observed_tracking_frame` of an unstamped frame: :meth:`_observe` and the
        compiled frame in one call (``x_prev`` and ``T_prev`` then as :meth:`_observe` leaves them); the kernel's
        code (:data:`~vsplan.control._kernels.NOT_OBSERVED`: nothing done)."""
        obs = self.observer
        assert obs is not None
        x = np.empty((self.n_points, 2))
        x_prev, T_prev = self._x_prev, self._T_prev
        observe = x_prev is not None and T_prev is not None
        if observe and not (obs.w.flags.writeable and obs.P.flags.writeable):  # PlaneDepthObserver.update's test
            self._observe(s)  # then the observer has seen s, whatever the frame's code
            return self._step(s, blk, self._cst, xi, obs.w, self._L_k, out, lam, gain, carry, tracking, mode)
        used = self._observed_step(s, blk, self._cst, xi, obs.w, obs.P, x_prev if observe else x,
                                   T_prev if observe else self._zero_T, x, self._L_k, out, lam, gain, carry, tracking,
                                   mode, observe)  # fmt: skip
        if used == self._kernels.OBSERVER_FALLBACK:  # the update's matrix form (PlaneDepthObserver.update), then again
            self._observe(s)
            used = self._step(s, blk, self._cst, xi, obs.w, self._L_k, out, lam, gain, carry, tracking, mode)
        elif used != self._kernels.NOT_OBSERVED:
            self._x_prev, self._T_prev = x, None
        return used

    def compiled_frames(self, k_offset: int = 0) -> CompiledLaw | None:
        """What a compiled closed loop (:func:`vsplan.servo._kernels.tracking_frames`) needs to run this law's
        unstamped frames as :meth:`twist` does (the loop's frame ``k`` is the law's ``k - k_offset``), or None where
        those frames are not all compiled (more than four marks with measured depths, measured depths gated by
        noise, an observer whose arrays are read-only)."""
        k, obs = self._kernels, self.observer
        if self._step is None:
            return None
        if self._depth_mode == k.MODEL_DEPTHS and self.model_depths.noise_px != 0:  # type: ignore[union-attr]
            return None  # the gate on the measured depths (ModelPlaneDepths.determined) stays in Python
        if obs is not None and not (obs.w.flags.writeable and obs.P.flags.writeable):
            return None
        cc = np.array([self.lam, self.integral_gain, self.lam_final, self._gain_final, self.integral_gain,
                       CARRY_MAX_INTEGRAL_RATIO, float(self.K_end), float(k_offset)])  # fmt: skip
        w, P = (self._w_k, np.eye(3)) if obs is None else (obs.w, obs.P)
        return CompiledLaw(self._packed, np.ascontiguousarray(self.integral_carry, dtype=float), self._cst, cc,
                           self._depth_mode, w, self._L_k, self._out_len, P)  # fmt: skip

    def compiled_state(self) -> tuple[Array, bool, Array, Array, Array]:
        """The state a compiled run of frames starts from and updates: the integral ``xi`` (6,) (a copy), whether
        the final phase's integral has restarted, the observer's previous measurement ``x_prev`` (N, 2) and twist
        ``T_prev`` (6,) (copies, zeros when unset) and whether each is set (2,)."""
        n = self.n_points
        have = np.array([self._x_prev is not None, self._T_prev is not None])
        x_prev = np.zeros((n, 2)) if self._x_prev is None else np.array(self._x_prev, dtype=float).reshape(n, 2)
        T_prev = np.zeros(6) if self._T_prev is None else np.array(self._T_prev, dtype=float)
        return np.array(self._xi, dtype=float), bool(self._final), x_prev, T_prev, have

    def set_compiled_state(self, xi: Array, final: bool, x_prev: Array, T_prev: Array, have: Array) -> None:
        """Take back the state a compiled run of frames left (:meth:`compiled_state`'s tuple)."""
        self._xi, self._final = xi, final
        if self.observer is not None:
            self._x_prev = x_prev if have[0] else None
            self._T_prev = T_prev if have[1] else None

    def compiled_info(self, k: int, out: Array) -> dict[str, Any]:
        """The ``info`` :meth:`twist` gives for an unstamped frame ``k`` from the law's output row ``out`` (18 + 2N,)
        of :func:`~vsplan.control._kernels.tracking_frame` (views into ``out``)."""
        tracking = k <= self.K_end
        _blk, ff, s_ref, ref_index, _carry = self._packed_rows[k if tracking else self.K_end]
        return {"phase": "track" if tracking else "final", "s_star": s_ref, "error": out[18:],
                "lambda": self.lam if tracking else self.lam_final, "ref_index": ref_index,
                "feedforward": ff if tracking else self._zero6, "integral": out[6:12],
                "marks_used": self._all_marks}  # fmt: skip

    def _carry_allowed(self, carry: float, xi: Array, ff: Array) -> float:
        """``rho_k`` of :func:`integral_carry`, or 1 where it would grow an integral term larger than
        :data:`CARRY_MAX_INTEGRAL_RATIO` of the feed-forward (not a feed-forward error: see there)."""
        if carry > 1.0 and self.integral_gain * math.sqrt(float(xi.dot(xi))) > CARRY_MAX_INTEGRAL_RATIO * math.sqrt(
            float(ff.dot(ff))
        ):
            return 1.0
        return carry

    def _motion_since(self, m: int) -> Array:
        """``dt sum_{j=m}^{k-1} L-hat_j T_j`` (2N,), normalized: the image motion the law's model predicts for
        the twists applied since frame ``m`` (those kept, :data:`STAMP_HISTORY_FRAMES`)."""
        moved = np.zeros(2 * self.n_points)
        for j, _T, dx in self._applied:
            if j >= m:
                moved += dx
        return moved

    def _observe_stamped(self, s: Array, m: int, fresh: bool) -> None:
        """:meth:`_observe` for a measurement of frame ``m``: the observer is corrected by the pair of
        measurements of frames ``m - 1`` and ``m`` with the twist applied at ``m - 1``; a stale measurement
        (the frame already given) does not correct it, and over a gap it is only predicted with the twists
        applied (a measurement of ``m`` paired with one of ``m - 2`` or older is not a one-period flow)."""
        assert self.observer is not None
        if not fresh:
            return
        x = self._norm(np.asarray(s, dtype=float))
        last = self._stamp
        applied = {j: T for j, T, _dx in self._applied if last is not None and last <= j < m}
        if self._x_prev is not None and last is not None and m == last + 1 and last in applied:
            self.observer.update(self._x_prev, x, applied[last])
        else:
            blank = np.full_like(x, np.nan)
            for j in sorted(applied):
                self.observer.update(blank, blank, applied[j])  # prediction only (no mark measured)
        self._x_prev = x

    def _observe(self, s: Array) -> None:
        """Correct the depth observer with the image motion from the previous measurement to ``s`` under the
        twist applied in between (see ``depth_observer``)."""
        assert self.observer is not None
        x = self._norm(np.asarray(s, dtype=float))
        if self._x_prev is not None and self._T_prev is not None:
            self.observer.update(self._x_prev, x, self._T_prev)
        self._x_prev, self._T_prev = x, None
