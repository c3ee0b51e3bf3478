"""Image-based tracking of the planned image trajectories, Mezouar & Chaumette 2000, sec. 4 (Eq. 14-16).

The planned method without the repulsive potential is this same controller on a plan computed with
``repulsion=False``: there is no separate class.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from vsplan.camera import InvalidInputError, interaction_matrix
from vsplan.control.base import (
    FINAL_GAIN,
    TRACKING_GAIN,
    Array,
    NormalizedCamera,
    check_depths,
    check_positive,
    default_integral_gain,
    pinv_full_rank,
)
from vsplan.control.depth_observer import PlaneDepthObserver
from vsplan.control.model_depths import ModelPlaneDepths
from vsplan.control.timing import PathLimits, TimedPath, smooth_path, time_path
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

    so where the feed-forward grows or shrinks (the time law accelerating, the path turning) the integral
    follows it at once instead of integrating the change: a plain integral (``rho = 1``) lags the change
    ``M df/dt`` by ``~ M (df/dt) / lambda_I`` (it rejects a step of the feed-forward's error, not a ramp),
    while the carried one only has to learn the change of ``M`` itself. When the reference comes to rest
    (``f -> 0``) the integral goes to 0 with it, so nothing is left to reset at the end of the path.
    ``rho_k = 1`` where ``f_k = 0`` (no feed-forward: no model to carry, e.g. the first frame of the backward
    difference) and on the last frame.

    **The gate** ``beta`` (:data:`CARRY_MIN_FRACTION`). ``M-hat_k`` is a ratio: what the integral holds that is
    *not* the feed-forward's error (pixel noise, a wrong plane's error, the transient learned just after rest)
    is divided by ``|f_k|`` too. Near rest, where ``|f_k|`` is small, ``rho`` is the ratio of two small
    feed-forwards (2-3 per frame while the time law accelerates from rest) and the product of the ``rho`` over
    the acceleration is ``|f_peak| / |f_1|``: the ungated carry amplified a wrong plane's error in 0.1 px noise
    until the marks left the image (trials 2 and 26 of
    ``tests/test_plane_normal.py::test_pixel_noise_does_not_switch_right_plans``). Below ``beta`` of the
    feed-forward's peak the carry may only shrink the integral (``0 <= rho <= 1``), never grow it. Measured
    (``tests/test_control_tracking.py``, ``tests/test_plane_normal.py``): the Fig. 7 case keeps 4.73 px for
    ``beta`` 0.1-0.5 and the noisy wrong-normal scenes all converge for ``beta`` 0.1-0.5 (trial 2 is lost at
    0.02, as without the gate); ``beta = 0.25`` is inside both ranges.

    **The integral's own size** (:data:`CARRY_MAX_INTEGRAL_RATIO`, applied frame by frame by the controller, as it
    depends on the state). A feed-forward error is a fraction of the feed-forward: on the Fig. 7 case (20 % on
    ``K`` and ``d*``) the integral term ``lambda_I |xi|`` is 0.11 (median) to 0.24 (max) of ``|f|`` where ``rho >
    1``. After a push or a target move the integral holds the disturbance's correction instead, and a replanned
    reference's feed-forward, growing from rest, grew it with itself: the fault table's target move with
    replanning tracked with 35.8 px instead of 12.7 px (frames 62-70), the push with 47.1 instead of 38.1 px.
    So ``rho > 1`` is applied only while ``lambda_I |xi| <= 0.5 |f|`` (``rho = 1`` otherwise): 12.6 px and
    38.1 px; the Fig. 7 case is unchanged (4.73 px), and of the first 200 ``broad_targets_20pct`` scenes 4 known
    and 15 planar runs move (none by more than 1 px worse, 5 better; every run converges).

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


class TrajectoryTrackingIBVS:
    r"""Track planned image trajectories ``s*(t)`` with the task function of Eq. (14)-(16), plus integral action.

    **The paper's law** (sec. 4). With the task function

    .. math::

       \mathbf{e} = \widehat{\mathbf{L}}^+ (\mathbf{s}(t) - \mathbf{s}^*(t))          \quad (14)

    and ``T = -lambda e - de/dt`` (Eq. 15) with ``de/dt = -L-hat^+ ds*/dt`` (Eq. 16), the discretized law is
    ``T = -lambda L-hat^+ (s_k - s*_k) + L-hat^+ (s*_{k+1} - s*_k) / dt`` (forward difference; the paper's is
    backward). ``L-hat = L(s*_k, Z*_k)`` (Eq. 4) at the *current desired* point (known target: the planned
    depths ``Z*_k``; planar target: ``Z*_k = rho_k d*-hat``, Eq. 8-9). Pixels are normalized with the
    estimated intrinsics ``K_hat``.

    **Why it lags under calibration error.** The true camera moves the image as ``ds/dt = L T``. With
    ``L L-hat^+ = I + Delta`` on the range of ``L-hat`` (``Delta`` ~ 20 % with 20 % errors on ``K`` and
    ``d*``: the feed-forward is scaled by ``d*-hat / d*`` in translation and distorted by ``K_hat``), the
    error ``e`` obeys

    .. math::

       \dot{\mathbf{e}} = -\lambda (\mathbf{I} + \Delta)\, \mathbf{e}
           + \Delta\, \widehat{\mathbf{L}}^+ \dot{\mathbf{s}}^*,

    so with the proportional term alone it settles at ``e ~ Delta L-hat^+ ds*/dt / lambda``: proportional to the
    reference speed and to the calibration error (on the Fig. 7 case, 7-8 px of the 12 px maximum error; the
    rest, ~4.5 px, is the H1 floor: no true camera pose reproduces the planned images exactly).

    **Integral action** (this class, ``integral_gain = lambda_I > 0``): Eq. (15) becomes

    .. math::

       \mathbf{T} = -\lambda\, \mathbf{e} - \lambda_I \int_0^t \mathbf{e}\, d\tau
           + \widehat{\mathbf{L}}^+ \frac{\partial \mathbf{s}^*}{\partial t}

    (discretized: ``xi_{k+1} = xi_k + dt e_k``, ``T_k = -lambda e_k - lambda_I xi_k + L-hat^+ ds*_k/dt``; below,
    the carried form, the default with a time law). The
    error now obeys ``e-ddot = -(I + Delta)(lambda e-dot + lambda_I e) + d/dt(Delta L-hat^+ ds*/dt)``: a
    feed-forward error that is constant or slowly varying is absorbed by the integral, and the error left
    is driven by its *rate of change* (the reference's acceleration, which the time law bounds) instead of
    its size. ``lambda_I = lambda^2 / 4`` places both poles at ``-lambda / 2`` (critically damped with the
    nominal model). The integral acts on ``e = L-hat^+ (s - s*)``, i.e. only in the 6 directions the camera
    can move: the part of ``s - s*`` no camera motion removes (the H1 floor) cannot wind it up. The integral
    acts while the reference moves; it estimates the feed-forward's error, which vanishes with the
    feed-forward when the time law brings the reference to rest, so once the reference has ended it is
    reset (measured on the Fig. 7 case in projection mode: the twist changes by 0.004 m/s there) and
    servoing continues on the constant final reference with the gain ``lam_final``, no feed-forward (sec. 5,
    "servoing is prolonged with a small gain and a constant reference") and the integral gain scaled by
    ``(lam_final / lam)^2`` (same damping ratio), which removes a constant actuation bias (a dynamically
    actuated arm stalled 0.63 px from the goal with the proportional term alone).

    **The integral carried along with the feed-forward** (``integral_follows_feedforward``, the default). A
    plain integral rejects a constant feed-forward error, not a changing one: the error ``Delta L-hat^+
    ds*/dt`` grows and shrinks with the feed-forward (the time law accelerating, the path turning), and the
    integral follows a ramp of it only with the lag ``~ (d/dt Delta L-hat^+ ds*/dt) / lambda_I``. Since that
    error is linear in the feed-forward ``f_k``, the integral is carried from frame to frame by the
    least-norm model of it, ``xi_{k+1} = rho_k (xi_k + dt e_k)``,
    ``rho_k = f_k . f_{k+1} / |f_k|^2`` (:func:`integral_carry`, where the mechanism is derived): it then
    has to learn only the change of ``Delta`` along the path, and it goes to zero with the feed-forward when the
    reference comes to rest. Measured with the camera moving at 0.8 of the command (the feed-forward's error
    exactly ``-0.2 f``): while the time law decelerates at 320 px/s^2 the plain integral's error grows by
    0.89 px (predicted ``0.2 a / (0.8 lambda_I)`` = 1.11 px), the carried one's by 0.00 px
    (``tests/test_control_tracking.py``).

    The carry scales *everything* the integral holds with the feed-forward, also what is not the
    feed-forward's error; near rest, where the feed-forward is small, ``rho`` is a ratio of small numbers and
    the ungated carry amplified a wrong plane's error in 0.1 px of pixel noise (before
    :class:`~vsplan.control.plane_normal.PlaneNormalCheck` rejects it: trials 2 and 26 of
    ``tests/test_plane_normal.py::test_pixel_noise_does_not_switch_right_plans`` were lost, 260 / 336 px of
    tracking error, where the plain integral converges). Below :data:`CARRY_MIN_FRACTION` of its peak the
    feed-forward may therefore only shrink the integral, never grow it (:func:`integral_carry`'s gate); with
    the gate those scenes converge. Measured on the first 200 scenes of ``broad_targets`` and
    ``broad_targets_20pct`` (projection mode, planned_known and planned_planar; plain -> carried): every run
    converges with both; on the 20 % scenes the median maximum tracking error drops 3.26 -> 1.95 px (known)
    and 5.57 -> 2.82 px (planar), its 95th percentile 4.89 -> 4.45 px (known) but rises 9.61 -> 10.82 px
    (planar: 13 scenes worse by more than 1 px, where the feedback oscillates with both; the worst, trial 178,
    10.4 -> 42.4 px, is the depth observer's estimate running away for four frames; with every rule of
    :func:`integral_carry`). With 0.1 px of noise
    (converged, plain -> carried: exact calibration known 163 -> 163, planar 160 -> 159; 20 %: 164 -> 164,
    150 -> 148) the runs that changed end 0.1-0.4 px from the goal image and 4-5 mm from the goal pose: the
    noisy desired image defines a goal pose several mm off for these targets, and which of the two laws meets
    the 2 mm tolerance on some frame is a lottery (about 18 % of both time out that way).
    Off (``integral_follows_feedforward = False``): the plain integral, ``rho = 1``.

    What the integral leaves on the Fig. 7 case (projection mode, the library's defaults with the depth
    observer, the plan keeping the disks' 12 mm radius off the border; ``tests/test_control_tracking.py``):
    plain, 5.91 px at frame 121 of 151, where the H1 floor is 4.34 px (least-squares best true
    image of the reference), the integral's equilibrium (the true image with ``L-hat_k^+ (s - s*) = 0``)
    4.57 px from the reference and the measured image 1.79 px from that equilibrium (lag, the feed-forward and
    its 20 % error shrinking after the path's turn at frames 100-110; the three are the worst mark's distances,
    not additive). Carried: 4.73 px at frame 120, floor 4.41 px, equilibrium 4.60 px, lag 0.76 px. On the
    gantry: 5.86 px plain, 4.73 px carried (``make reproduce-figures``).

    **Time parameterisation** (the paper leaves it open). Exactly one of:

    * ``limits`` (a :class:`~vsplan.control.timing.PathLimits`; ``max_speed_px_s`` alone is a shorthand for
      a pixel speed limit without acceleration limit): the plan is smoothed (its barrier zig-zag averaged
      out) and timed from rest to rest within the image and camera speed and acceleration limits
      (:mod:`vsplan.control.timing`); needs ``gMk`` for the camera limits.
    * ``plan_dt`` (default: the control period ``dt``, the paper's discretization): the raw plan advances
      one sample every ``plan_dt`` seconds, linearly interpolated in between.

    **Partial occlusion.** Marks given as NaN (not measured) are left out of Eq. (14): ``e`` and ``L-hat`` keep
    the rows of the measured marks, which suffice while they give ``L-hat`` rank 6 (three points in general
    position); otherwise the twist is NaN and ``info["lost"]`` says why. The feed-forward is the reference's
    and keeps every mark. ``info["marks_used"]`` (N,) bool says which marks were used.

    The reference at every control frame ``0 .. K_end`` is resampled once at construction, and ``L-hat^+``
    and the feed-forward are precomputed for every frame, so :meth:`twist` costs a few small matrix-vector
    products. ``L-hat^+`` comes from the normal equations (:func:`vsplan.control.base.pinv_full_rank`).

    Parameters
    ----------
    s_star : array_like, shape (steps, N, 2)
        Planned image points ``s*_k`` in pixels (``PlanResult.features``), ``N >= 3``.
    Z_star : array_like, shape (steps, N)
        Depths used in ``L-hat`` (m): ``Z*_k`` or ``rho_k * d*-hat`` (``PlanResult.reference_depths``).
    K_hat : array_like, shape (3, 3)
        Estimated intrinsics (px), used to normalize ``s`` and ``s*``.
    dt : float
        Control period (s); also the ``Delta t`` of the feed-forward difference.
    lam : float
        Gain ``lambda`` while tracking (1/s).
    lam_final : float
        Gain on the constant final reference once the path has ended (1/s).
    feedforward : {"backward", "forward", "none"} or bool
        The estimate of ``L-hat^+ ds*/dt``. ``"backward"`` (or True, the default): the paper's
        ``L-hat^+ (s*_k - s*_{k-1}) / dt``. ``"forward"``: ``L-hat^+ (s*_{k+1} - s*_k) / dt``, the motion the
        reference makes over the period the twist is applied (no one-frame lag). ``"none"`` (or False):
        pure feedback, for comparison.
    plan_dt : float, optional
        Seconds per raw plan sample (see above). Default ``dt`` when no ``limits`` are given.
    max_speed_px_s : float, optional
        Shorthand for ``limits = PathLimits(max_speed_px_s)``.
    limits : PathLimits, optional
        Time law of the smoothed plan. Exclusive with ``plan_dt`` and ``max_speed_px_s``.
    gMk : array_like, shape (steps, 4, 4), optional
        Planned camera poses (``PlanResult.gMk``), for the camera speed limits.
    integral_gain : float or None
        ``lambda_I`` (1/s^2), >= 0; 0 is the paper's proportional law; None (default):
        :func:`~vsplan.control.base.default_integral_gain` of ``lam``, as the config's ``servo.integral_gain``.
    depth_observer : bool
        False (the paper's): ``L-hat = L(s*_k, Z*_k)`` with the plan's depths. True: the feedback term of
        Eq. (14) uses ``L-hat_k = L(s*_k, Z-hat_k)``, ``1 / Z-hat_kj = x-bar*_kj^T w-hat_k``, the depths of the
        target plane estimated online from the image motion by
        :class:`~vsplan.control.depth_observer.PlaneDepthObserver`:

        .. math:: \mathbf{T} = -\lambda\, \widehat{\mathbf{L}}_k^+(\widehat{\mathbf{Z}}_k)
                  (\mathbf{s} - \mathbf{s}^*_k) - \lambda_I \boldsymbol{\xi}
                  + \mathbf{L}^+(\mathbf{s}^*_k, \mathbf{Z}^*_k)\, \frac{\partial \mathbf{s}^*}{\partial t}

        The error obeys ``de/dt = -lambda L-hat_k^+ L e + ...``: its stability is that of the loop matrix
        ``L-hat_k^+ L``, which the plan's depth *ratios* (from the normal of Eq. 7, biased by a wrong
        ``K_hat``, Eq. 12) can make lose positivity; the motion shows the depths the loop sees (measured in
        that module's docstring). The feed-forward keeps the plan's ``L(s*_k, Z*_k)``: it is the plan's camera
        velocity (the observed depths in it raised the Fig. 7 case's maximum tracking error on the gantry
        from 5.61 to 7.32 px: what a depth absorbs of the ``K_hat`` error in the flow is not the plan's motion;
        in the feedback only: 5.73 px; exact calibration, Fig. 6: 0.28 px).
        The first frame uses the plan's depths (no motion yet); so does a frame where the estimate puts a
        point behind the camera.
    model_points : array_like, shape (N, 3), optional
        A known planar target's model (m), for a known-target plan: the feedback term of Eq. (14) uses
        ``L-hat_k = L(s*_k, Z-hat)`` with ``Z-hat`` the depths of the marks *measured in the current image*
        from the model-to-image homography (:class:`~vsplan.control.model_depths.ModelPlaneDepths`: their
        ratios do not depend on the intrinsics, only their common scale does), the feed-forward keeping the
        plan's ``L(s*_k, Z*_k)`` as with ``depth_observer``. The plan's depths come from a pose estimated with
        ``K_hat``: their ratios are wrong with a wrong ``K_hat``, and on a small target, where only the
        perspective separates ``v_x`` from ``omega_y``, that is enough to give ``L-hat^+ L`` an eigenvalue
        with a negative real part (measured in that module's docstring). A frame where a mark is not
        measured uses the plan's depths. Exclusive with ``depth_observer``.
    integral_follows_feedforward : bool or None
        True: the integral is carried from frame to frame with the feed-forward,
        ``xi_{k+1} = rho_k (xi_k + dt e_k)`` (:func:`integral_carry`, gated near rest); False: the plain
        integral (``rho = 1``). None (default): True with a time law (``limits`` / ``max_speed_px_s``), False
        with ``plan_dt`` (the raw plan, one sample per ``plan_dt``): there the feed-forward keeps the plan's
        barrier zig-zag, ``rho`` follows it frame by frame (0.14-2.19 on a ``calibration_error`` scene whose
        feed-forward alternates between 0.07 and 0.03 m/s every frame) and the carried integral injects that
        chatter into the twist (``configs/sweeps/calibration_error.toml``, 40 % error: 13 planar runs lost by
        less than 1.5 px at the border, 11 of which converge with the plain integral).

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
    ) -> None:
        s_star = np.asarray(s_star, dtype=float)
        if s_star.ndim != 3 or s_star.shape[2] != 2 or s_star.shape[0] < 1:
            raise InvalidInputError(f"s_star must have shape (steps, N, 2), got {s_star.shape}")
        if s_star.shape[1] < 3:
            raise InvalidInputError(f"s_star: need at least 3 points for a rank-6 L, got {s_star.shape[1]}")
        if not np.all(np.isfinite(s_star)):
            raise InvalidInputError("s_star contains NaN or inf")
        Z_star = check_depths(Z_star, "Z_star", s_star.shape[:2])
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
        if sum(x is not None for x in (plan_dt, max_speed_px_s, limits)) > 1:
            raise InvalidInputError("give one of plan_dt, max_speed_px_s or limits")
        if max_speed_px_s is not None:
            limits = PathLimits(check_positive(max_speed_px_s, "max_speed_px_s"))
        self.limits = limits
        self.max_speed_px_s = None if limits is None else limits.max_speed_px_s
        self.plan_dt = self.dt if plan_dt is None else check_positive(plan_dt, "plan_dt")
        self._norm = NormalizedCamera(K_hat)
        self.K_hat = self._norm.K_hat
        self.n_points = int(s_star.shape[1])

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
        if depth_observer and model_points is not None:
            raise InvalidInputError("give depth_observer or model_points, not both")
        self.observer = (PlaneDepthObserver(self.x_ref[0], self.Z_ref[0], self.dt, float(self.K_hat[0, 0]))
                         if depth_observer else None)  # fmt: skip
        self.model_depths = None if model_points is None else ModelPlaneDepths(model_points, self.K_hat)
        if self.model_depths is not None and len(self.model_depths.ab) != n:
            raise InvalidInputError(f"model_points has {len(self.model_depths.ab)} marks, the plan {n}")
        self._x_prev: Array | None = None
        self._T_prev: Array | None = None
        self.L_pinv = np.ascontiguousarray(self.L_pinv)
        self.ff = np.ascontiguousarray(self.ff)
        self._flat_ref = self.x_ref.reshape(n_frames, 2 * n)
        self._all_marks = np.ones(n, dtype=bool)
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
        self._setup_kernel()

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
        self._cst = _kernels.pack_constants(self._norm._pp, self._norm._inv_f, ab, K_inv, self.dt, q, r)
        # one packed row per frame (x*_k, L-hat_k^+, feed-forward, x*_k as points: the same floats), then what the
        # frame's info needs, and the carry factor
        packed = _kernels.pack_frame_rows(self._flat_ref, self.L_pinv, self.ff, self.x_ref)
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
        return list(zip(self._flat_ref, self.L_pinv, self.ff, self.s_ref, self.ref_index.tolist(), self.L,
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

        **Time-stamped measurements** (``measured_at``). A measurement taken at frame ``m < k`` (a dropped
        frame re-delivers the last one; a latency delivers an older one) is not compared with the reference
        of frame ``k``, which has moved on since: it is first moved forward by the image motion that the
        twists applied at frames ``m .. k-1`` cause in the model of the law,

        .. math:: \hat{\mathbf{x}}_k = \mathbf{x}_m + \Delta t \sum_{j=m}^{k-1} \widehat{\mathbf{L}}_j \mathbf{T}_j

        (normalized coordinates, ``L-hat_j`` the interaction matrix the law used at frame ``j``, Eq. 4), and
        Eq. (14) is evaluated on ``x-hat_k - x*_k``. A stale measurement compared with the moving reference
        reads the reference's motion as a tracking error: the feedback then adds the feed-forward once more per
        stale frame, and the first fresh frame corrects the accumulated overshoot at once (30 % dropped frames
        on the Figure 5 case: a mark jumped more than the tracker's 30 px gate at frame 110). The depth
        observer is corrected only by a pair of measurements of consecutive frames, with the twist applied
        between them, and only predicted otherwise. Without ``measured_at`` (the default, a plant that does
        not stamp) every measurement is taken to be of frame ``k``.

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
            ``error`` (2N,) the
            normalized error ``x - x*_k``, ``lambda``, ``ref_index`` (fractional plan index),
            ``feedforward`` (6,) the feed-forward screw actually added, ``integral`` (6,) the integral term
            ``-lambda_I xi`` added; with ``measured_at < k`` also ``s_predicted`` (N, 2) px, the measurement
            moved forward to frame ``k``, and ``s_star_measured`` (N, 2) px, the reference of the frame it was
            measured at (what the loop's tracking error compares it with).
        """
        tracking = k <= self.K_end
        kk = k if tracking else self.K_end
        stamped = measured_at is not None
        observed = self.observer is None  # whether the observer has seen s (none to update)
        if not stamped and self._step is not None:  # the common frame, compiled (the observer's update with it)
            compiled = self._compiled_twist(s, k, kk, tracking, False)
            if type(compiled) is tuple:
                return compiled
            observed = observed or compiled
        flat_ref, P, ff, s_ref, ref_index, Lk, carry = self._rows[kk]
        if stamped:
            if measured_at > k:  # type: ignore[operator]
                raise InvalidInputError(f"measured_at = {measured_at} is after the control frame k = {k}")
            fresh = measured_at != self._stamp
        # The feedback's L-hat_k = L(s*_k, Z-hat): the observer's depths (none before any motion, k = 0) or the
        # ones measured in the image s (a stale one's: its frame's); the plan's where there are none (or a
        # point would be behind the camera). The feed-forward ff stays the plan's.
        Z = None
        if not observed:
            if stamped:
                self._observe_stamped(s, int(measured_at), fresh)  # type: ignore[arg-type]
            else:
                self._observe(s)
        if self._step is not None and stamped and measured_at == k:  # nothing to predict: the compiled frame
            compiled = self._compiled_twist(s, k, kk, tracking, True)
            if type(compiled) is tuple:
                return compiled
        if self.observer is not None:
            if k > 0:
                Z = self.observer.depths(self.x_ref[kk])
        elif self.model_depths is not None:
            Z = self.model_depths.depths(s)
        if Z is not None:
            Lk = interaction_matrix(self.x_ref[kk], Z)
            P = pinv_full_rank(Lk)
        x = self._norm.flat(s)
        moved = None
        if stamped:
            self._stamp = measured_at
            if measured_at < k:  # type: ignore[operator]
                moved = self._motion_since(int(measured_at))  # type: ignore[arg-type]
                x = x + moved
        e = x - flat_ref
        if math.isfinite(e.dot(e)):  # every mark measured (one dot product: NaN and inf propagate)
            used, full = self._all_marks, True
        else:
            used = np.isfinite(e).reshape(-1, 2).all(axis=1)
            full = bool(used.all())
        if full:
            task = P.dot(e)  # Eq. (14) (ndarray.dot: the same product as @, at a third of the call cost)
        else:  # partial occlusion: Eq. (14) on the measured marks, while their L-hat keeps rank 6
            rows = np.repeat(used, 2)
            Lv = Lk[rows]
            sv = np.linalg.svd(Lv, compute_uv=False) if Lv.shape[0] >= 6 else np.zeros(1)
            if sv.size < 6 or sv[-1] < RANK_TOL * sv[0]:
                missing = ", ".join(str(j) for j in np.flatnonzero(~used))
                info = {"phase": "track" if tracking else "final", "s_star": s_ref, "marks_used": used,
                        "lost": f"marks {missing} not measured: the {int(used.sum())} measured marks do not give "
                                f"a rank-6 interaction matrix"}  # fmt: skip
                return np.full(6, np.nan), info
            task = pinv_full_rank(Lv) @ e[rows]
        integral = self._gi0 * self._xi  # -lambda_I xi
        if tracking:
            lam = self.lam
            T = ff - self._lam0 * task
            T += integral
            carry = self._carry_allowed(carry, self._xi, ff)
            self._xi = (self._xi + self._dt0 * task) * carry  # carried along with the feed-forward (integral_carry)
        else:
            lam = self.lam_final
            ff = np.zeros(6)
            if k == self.K_end + 1 or not self._final:
                self._xi = np.zeros(6)  # the feed-forward error it absorbed has ended with the reference
                self._final = True
            integral = self._gf0 * self._xi
            T = self._lf0 * task + integral
            self._xi = self._xi + self._dt0 * task

        info = {
            "phase": "track" if tracking else "final",
            "s_star": s_ref,
            "error": e,
            "lambda": lam,
            "ref_index": ref_index,
            "feedforward": ff,
            "integral": integral,
            "marks_used": used,
        }
        if moved is not None:
            info["s_predicted"] = s + moved.reshape(-1, 2) @ self.K_hat[:2, :2].T
            info["s_star_measured"] = self.s_ref[min(int(measured_at), self.K_end)]  # type: ignore[arg-type]
        if self.observer is not None:
            self._T_prev = T if math.isfinite(T.dot(T)) else None
        if stamped and math.isfinite(T.dot(T)):
            self._applied.append((k, T, self.dt * Lk.dot(T)))
        return T, info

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
