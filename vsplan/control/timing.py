r"""A time law for a planned path: smoothing, then speed- and acceleration-limited timing.

The planner returns a *geometric* path (samples ``k = 0 .. S-1`` of the image points ``s*_k``, their depths
and the camera poses ``gMk``), not a trajectory in time; sec. 4 of the paper tracks it at one sample per
control period, which makes the reference's speed follow the planner's variable step. Here the path is
timed as a robot trajectory would be:

1. **Smoothing** (:func:`smooth_path`). Eq. (3)'s barrier is discontinuous at the edge of its set ``C``, so a
   path that runs along the barrier zig-zags: a point creeps forward a few steps and jumps back (on the
   paper's planar plan, every ~6 steps), and its step-by-step arc length is 2-3.6x its arc length sampled
   every 50 steps (DESIGN.md). Timed along the zig-zag, the reference would move at a third of the intended
   speed and shake. The samples (points, depths, poses) are low-pass filtered along the step index with a
   Gaussian of standard deviation ``sigma`` steps, padded by point reflection about both ends so the first
   and last samples (the measured initial and desired images) are kept exactly. ``sigma`` is chosen from the
   path itself: the smallest of ``0, 1, 2, 4, ...`` steps at which the path's arc length is stationary, i.e.
   changes by less than ``arc_rtol`` when ``sigma`` doubles (the zig-zag has been averaged out, while the
   path's own curvature, which shortens the arc only slowly, is kept). A smooth path gets ``sigma = 0``.

2. **Timing** (:func:`time_path`). The path parameter is the image arc length of the fastest point,

   .. math::

      \sigma_i = \sum_{l=1}^{i} \max_j \lVert \mathbf{s}^*_{l,j} - \mathbf{s}^*_{l-1,j} \rVert \quad (\mathrm{px}),

   so that an image speed limit is ``\dot\sigma \le v_{px}``. The camera's translation and rotation per unit of
   ``sigma`` (``|dt|/d\sigma`` in m/px, ``|d\theta|/d\sigma`` in rad/px, from the smoothed ``gMk``) turn
   the camera speed limits into more bounds on ``\dot\sigma``, and the acceleration limits likewise
   (tangential acceleration along the path). The speed profile ``\dot\sigma(\sigma)`` is the largest one
   that starts and ends at rest and respects every bound: a forward pass
   ``v_{i+1} = \min(v_{max,i+1}, \sqrt{v_i^2 + 2 a_i \Delta\sigma_i})`` and a backward pass of the same form
   (the classical phase-plane construction of time-optimal motion along a path). Its duration is the
   plan's duration; the servo's time budget follows from it (the tracking controller's ``duration_s``).

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from vsplan._types import Array
from vsplan.errors import InvalidInputError

#: Relative change of the arc length below which the smoothing scale is accepted (see :func:`smoothing_scale`).
ARC_RTOL = 0.01
#: Gaussian support, in standard deviations, on each side of a sample.
TRUNCATE = 4.0
#: Resolution (px of the path parameter) of the grid the speed profile is computed on.
GRID_PX = 0.25


@dataclass(frozen=True)
class PathLimits:
    """Speed and acceleration limits of the reference (``None``: not limited).

    Attributes
    ----------
    max_speed_px_s : float
        Image speed of the fastest reference point (px/s).
    max_accel_px_s2 : float or None
        Its tangential acceleration along the path (px/s^2).
    max_speed_m_s, max_accel_m_s2 : float or None
        Speed (m/s) and acceleration (m/s^2) of the planned camera origin (the plan's ``gMk``; for a planar
        plan its translation is scaled by the estimate ``d*-hat``).
    max_speed_rad_s, max_accel_rad_s2 : float or None
        Angular speed (rad/s) and acceleration (rad/s^2) of the planned camera.
    """

    max_speed_px_s: float
    max_accel_px_s2: float | None = None
    max_speed_m_s: float | None = None
    max_accel_m_s2: float | None = None
    max_speed_rad_s: float | None = None
    max_accel_rad_s2: float | None = None

    def __post_init__(self) -> None:
        for name in ("max_speed_px_s", "max_accel_px_s2", "max_speed_m_s", "max_accel_m_s2", "max_speed_rad_s",
                     "max_accel_rad_s2"):  # fmt: skip
            v = getattr(self, name)
            if v is None and name == "max_speed_px_s":
                raise InvalidInputError(f"limits.{name} is required")
            if v is not None and not (math.isfinite(float(v)) and float(v) > 0):
                raise InvalidInputError(f"limits.{name} must be finite and > 0, got {v}")


@dataclass(frozen=True)
class SmoothedPath:
    """A planned path after :func:`smooth_path`.

    Attributes
    ----------
    features : ndarray, shape (S, N, 2)
        Smoothed image points (px); ``features[0]`` and ``features[-1]`` are the input's.
    depths : ndarray, shape (S, N)
        Smoothed depths (m).
    gMk : ndarray, shape (S, 4, 4) or None
        Smoothed camera poses (rotations re-normalized), if poses were given.
    sigma_steps : float
        Standard deviation of the Gaussian used (steps; 0 = unsmoothed).
    max_deviation_px : float
        Largest distance between a smoothed point and its raw sample (px).
    chatter_ratio : float
        Step-by-step arc length of the raw path over that of the smoothed one (fastest-point measure, >= 1).
    """

    features: Array
    depths: Array
    gMk: Array | None
    sigma_steps: float
    max_deviation_px: float
    chatter_ratio: float


@dataclass(frozen=True)
class TimedPath:
    """A smoothed path with its time law.

    Attributes
    ----------
    path : SmoothedPath
    sigma : ndarray, shape (S,)
        Path parameter of each sample: image arc length of the fastest point (px), from 0.
    time_s : ndarray, shape (S,)
        Time at which the reference passes each sample (s), from 0.
    duration_s : float
        ``time_s[-1]``.
    grid_sigma, grid_time, grid_speed : ndarray, shape (G,)
        The speed profile's grid (px of ``sigma``, every ~0.25 px), the time at each node (s) and the speed
        ``sigma-dot`` there (px/s); between nodes the acceleration is constant.
    """

    path: SmoothedPath
    sigma: Array
    time_s: Array
    duration_s: float
    grid_sigma: Array
    grid_time: Array
    grid_speed: Array

    def sigma_at(self, t: ArrayLike) -> Array:
        """Path parameter ``sigma(t)`` (px) at times ``t`` (s): exact within each constant-acceleration segment."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration_s)
        if self.grid_time.shape[0] < 2:
            return np.zeros_like(t)
        i = np.clip(np.searchsorted(self.grid_time, t, side="right") - 1, 0, self.grid_time.shape[0] - 2)
        tau = t - self.grid_time[i]
        v0, v1 = self.grid_speed[i], self.grid_speed[i + 1]
        h = self.grid_time[i + 1] - self.grid_time[i]
        acc = np.where(h > 0, (v1 - v0) / np.where(h > 0, h, 1.0), 0.0)
        return np.minimum(self.grid_sigma[i] + v0 * tau + 0.5 * acc * tau * tau, self.grid_sigma[i + 1])

    def sample_index(self, t: ArrayLike) -> Array:
        """Fractional sample index of the reference at times ``t`` (s), clamped to the path; shape of ``t``."""
        t = np.asarray(t, dtype=float)
        keep = np.concatenate(([True], np.diff(self.sigma) > 0))
        if keep.sum() < 2 or self.duration_s <= 0:
            return np.zeros_like(t)
        sig = self.sigma_at(t)
        return np.interp(sig, self.sigma[keep], np.arange(self.sigma.shape[0], dtype=float)[keep])


def _reflect_filter(x: Array, sigma: float) -> Array:
    """Gaussian filter of ``x`` (S, ...) along axis 0, padded by point reflection about both end samples."""
    if sigma <= 0 or x.shape[0] < 3:
        return x.copy()
    pad = min(int(TRUNCATE * sigma + 0.5) + 1, x.shape[0] - 1)
    head = 2.0 * x[:1] - x[pad:0:-1]
    tail = 2.0 * x[-1:] - x[-2 : -pad - 2 : -1]
    y = gaussian_filter1d(np.concatenate((head, x, tail)), sigma, axis=0, mode="nearest", truncate=TRUNCATE)
    y = y[pad : pad + x.shape[0]]
    y[0], y[-1] = x[0], x[-1]  # exact by symmetry up to round-off; make it exact
    return y


def fastest_point_arc(features: Array) -> Array:
    """Cumulative image arc length of the fastest point, ``sigma_i`` (px), shape (S,)."""
    seg = np.linalg.norm(np.diff(features, axis=0), axis=2).max(axis=1) if features.shape[0] > 1 else np.zeros(0)
    return np.concatenate(([0.0], np.cumsum(seg)))


def smoothing_scale(features: ArrayLike, arc_rtol: float = ARC_RTOL) -> float:
    """The smallest Gaussian scale (steps) at which the path's arc length is stationary.

    Candidates ``0, 1, 2, 4, ...`` steps (up to an eighth of the path); the first ``sigma`` with
    ``(A(sigma) - A(2 sigma)) / A(sigma) < arc_rtol`` is returned (``A(0)`` vs ``A(1)`` for ``sigma = 0``),
    where ``A`` is the fastest-point arc length of the filtered path.

    Parameters
    ----------
    features : array_like, shape (S, N, 2)
        Planned image points (px).
    arc_rtol : float
        Relative arc-length change that counts as stationary.

    Returns
    -------
    float
        ``sigma`` in steps.
    """
    f = np.asarray(features, dtype=float)
    cap = max(1.0, f.shape[0] / 8.0)
    cands = [0.0] + [2.0**i for i in range(0, 20) if 2.0**i <= cap]
    arcs = [fastest_point_arc(_reflect_filter(f, s))[-1] for s in cands]
    for i in range(len(cands) - 1):
        a0, a1 = arcs[i], arcs[i + 1]
        if a0 <= 0 or (a0 - a1) / a0 < arc_rtol:
            return cands[i]
    return cands[-1]


def _smooth_poses(gMk: Array, sigma: float) -> Array:
    out = gMk.copy()
    out[:, :3, 3] = _reflect_filter(gMk[:, :3, 3], sigma)
    q = Rotation.from_matrix(gMk[:, :3, :3]).as_quat()
    flip = np.concatenate(([1.0], np.sign(np.einsum("ij,ij->i", q[1:], q[:-1]))))
    flip[flip == 0] = 1.0
    q = q * np.cumprod(flip)[:, None]  # a continuous sign along the path
    qs = _reflect_filter(q, sigma)
    out[:, :3, :3] = Rotation.from_quat(qs / np.linalg.norm(qs, axis=1, keepdims=True)).as_matrix()
    return out


def smooth_path(
    features: ArrayLike,
    depths: ArrayLike,
    gMk: ArrayLike | None = None,
    sigma_steps: float | None = None,
    arc_rtol: float = ARC_RTOL,
) -> SmoothedPath:
    """Low-pass filter a planned path along its step index (see the module docstring).

    Parameters
    ----------
    features : array_like, shape (S, N, 2)
        Planned image points (px).
    depths : array_like, shape (S, N)
        Their depths (m), filtered the same way.
    gMk : array_like, shape (S, 4, 4), optional
        Planned camera poses (translation m), filtered (quaternions with a continuous sign, re-normalized).
    sigma_steps : float, optional
        Gaussian standard deviation (steps). Default: :func:`smoothing_scale`.
    arc_rtol : float
        Passed to :func:`smoothing_scale`.

    Returns
    -------
    SmoothedPath
    """
    f = np.asarray(features, dtype=float)
    Z = np.asarray(depths, dtype=float)
    if f.ndim != 3 or f.shape[2] != 2 or Z.shape != f.shape[:2]:
        raise InvalidInputError(f"features (S, N, 2) and depths (S, N) expected, got {f.shape} and {Z.shape}")
    sigma = smoothing_scale(f, arc_rtol) if sigma_steps is None else float(sigma_steps)
    if not (math.isfinite(sigma) and sigma >= 0):
        raise InvalidInputError(f"sigma_steps must be >= 0, got {sigma_steps}")
    fs = _reflect_filter(f, sigma)
    Zs = _reflect_filter(Z, sigma)
    poses = None
    if gMk is not None:
        poses = np.asarray(gMk, dtype=float)
        if poses.shape != (f.shape[0], 4, 4):
            raise InvalidInputError(f"gMk must have shape {(f.shape[0], 4, 4)}, got {poses.shape}")
        poses = _smooth_poses(poses, sigma)
    a_raw = fastest_point_arc(f)[-1]
    a_s = fastest_point_arc(fs)[-1]
    dev = float(np.linalg.norm(fs - f, axis=2).max()) if f.size else 0.0
    return SmoothedPath(fs, Zs, poses, sigma, dev, float(a_raw / a_s) if a_s > 0 else 1.0)


def _speed_profile(ds: Array, vmax: Array, amax: Array) -> Array:
    """Forward-backward pass: speeds at the grid nodes (n,), from rest to rest, ``v <= vmax``, ``|a| <= amax``.

    ``ds`` (n-1,) segment lengths, ``vmax`` (n,) node speed bounds, ``amax`` (n-1,) segment acceleration bounds.
    """
    n = vmax.shape[0]
    v = np.minimum(vmax, np.inf)
    v[0] = v[-1] = 0.0
    two_a_ds = 2.0 * amax * ds
    for i in range(n - 1):
        v[i + 1] = min(v[i + 1], math.sqrt(v[i] * v[i] + two_a_ds[i]))
    for i in range(n - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] * v[i + 1] + two_a_ds[i]))
    return v


def time_path(path: SmoothedPath, limits: PathLimits) -> TimedPath:
    """Time a smoothed path: the fastest profile from rest to rest within ``limits`` (module docstring).

    Parameters
    ----------
    path : SmoothedPath
    limits : PathLimits
        The camera limits need ``path.gMk``; without poses only the image limits apply.

    Returns
    -------
    TimedPath
    """
    f = path.features
    S = f.shape[0]
    sig = fastest_point_arc(f)
    total = float(sig[-1])
    if S < 2 or total <= 1e-9:
        return TimedPath(path, sig, np.zeros(S), 0.0, np.zeros(1), np.zeros(1), np.zeros(1))
    dsig = np.diff(sig)
    # camera motion per px of sigma, per plan segment (0 where sigma does not advance)
    per_px: dict[str, Array] = {}
    if path.gMk is not None:
        dtr = np.linalg.norm(np.diff(path.gMk[:, :3, 3], axis=0), axis=1)
        R = Rotation.from_matrix(path.gMk[:, :3, :3])
        dth = (R[:-1].inv() * R[1:]).magnitude()
        with np.errstate(divide="ignore", invalid="ignore"):
            per_px["m"] = np.where(dsig > 0, dtr / dsig, 0.0)
            per_px["rad"] = np.where(dsig > 0, dth / dsig, 0.0)
    # grid on sigma; each node takes the bounds of the plan segment it lies in
    n = max(3, int(math.ceil(total / GRID_PX)) + 1)
    grid = np.linspace(0.0, total, n)
    seg = np.clip(np.searchsorted(sig, grid, side="right") - 1, 0, S - 2)
    vmax = np.full(n, float(limits.max_speed_px_s))
    amax_node = np.full(n, np.inf if limits.max_accel_px_s2 is None else float(limits.max_accel_px_s2))
    for unit, vlim, alim in (("m", limits.max_speed_m_s, limits.max_accel_m_s2),
                             ("rad", limits.max_speed_rad_s, limits.max_accel_rad_s2)):  # fmt: skip
        if unit not in per_px:
            continue
        rate = per_px[unit][seg]
        with np.errstate(divide="ignore"):
            if vlim is not None:
                vmax = np.minimum(vmax, np.where(rate > 0, vlim / rate, np.inf))
            if alim is not None:
                amax_node = np.minimum(amax_node, np.where(rate > 0, alim / rate, np.inf))
    amax = np.minimum(amax_node[:-1], amax_node[1:])
    dgrid = np.diff(grid)
    v = _speed_profile(dgrid, vmax, amax)
    tg = np.concatenate(([0.0], np.cumsum(2.0 * dgrid / (v[:-1] + v[1:]))))
    t_samples = np.interp(sig, grid, tg)
    return TimedPath(path, sig, t_samples, float(tg[-1]), grid, tg, v)


__all__ = [
    "ARC_RTOL",
    "PathLimits",
    "SmoothedPath",
    "TimedPath",
    "fastest_point_arc",
    "smooth_path",
    "smoothing_scale",
    "time_path",
]
