"""The controller interface shared by every visual-servoing law, and small linear-algebra helpers.

A controller maps the measured image points ``s`` (pixels) at control frame ``k`` to the camera velocity
screw ``T = (v, w)`` expressed in the camera frame (m/s, rad/s), plus a dict of loggable internals.
Every controller converts pixels to normalized coordinates with the *estimated* intrinsics ``K_hat``, as
a real system would, and works in normalized coordinates internally.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.camera import validate_K
from vsplan.errors import InvalidInputError

#: Default gain lambda (1/s) of the regulators (:class:`~vsplan.control.ClassicalIBVS`, :class:`~vsplan.control.PBVS`,
#: :class:`~vsplan.control.Servo25D`): the one value, which :class:`vsplan.config.ServoConfig` ``gain`` reads (0.5/s:
#: on the paper's case 1/s saturates the wrist and moves a mark 30.3 px in PBVS's first frame; see there).
REGULATOR_GAIN = 0.5
#: Default gain lambda (1/s) of the trajectory tracking law (Eq. 15, :class:`~vsplan.control.TrajectoryTrackingIBVS`)
#: and of its final phase: the one value each, which :class:`vsplan.config.ServoConfig` ``tracking_gain`` and
#: ``final_gain`` read (the reasons are in that class's docstring).
TRACKING_GAIN = 12.0
FINAL_GAIN = 1.5


def default_integral_gain(lam: float) -> float:
    r"""The tracking law's integral gain when none is given: ``lambda_I = lambda^2 / 2`` (1/s^2).

    .. math:: \lambda_I = \lambda^2 / 2

    (damping ratio :math:`1/\sqrt{2}` of the nominal loop :math:`\ddot\xi + \lambda \dot\xi + \lambda_I \xi = 0`).
    """
    return 0.5 * float(lam) ** 2


@runtime_checkable
class Controller(Protocol):
    """A visual-servoing control law.

    Methods
    -------
    reset()
        Forget any internal state (previous pose estimate, homography candidate, ...). ``run_servo`` calls
        it before the first frame, so one controller object can be reused for several runs.
    twist(s, k)
        Camera screw ``T`` (6,) for the measured points ``s`` (N, 2) px at control frame ``k`` (0-based,
        time ``k * dt``), and an ``info`` dict. Keys used by :func:`vsplan.servo.loop.run_servo` when
        present: ``"s_star"`` (N, 2) px, the reference the controller tracks at this frame (only
        controllers with a time-varying reference set it); ``"phase"`` (str); ``"failure"`` (str, why the
        twist is not finite). Other keys (``"error"``, ``"lambda"``, ...) are logged as they are.
    reference_ended(k)
        Whether the reference is constant from frame ``k`` on (always True for a regulator). The loop
        evaluates convergence only on frames where it is True.

    A controller with the class attribute ``accepts_stamps = True`` also takes ``twist(s, k, measured_at=m)``,
    the frame ``m <= k`` at which ``s`` was measured (:attr:`vsplan.plant.Observation.frame`); see
    :func:`controller_twist`.
    """

    def reset(self) -> None: ...

    def twist(self, s: Array, k: int) -> tuple[Array, dict[str, Any]]: ...

    def reference_ended(self, k: int) -> bool: ...


def controller_twist(ctl: Any, s: Array, k: int, measured_at: int | None) -> tuple[Array, dict[str, Any]]:
    """``ctl.twist(s, k)``, with ``measured_at`` when it is known and the controller accepts stamps.

    The one place that decides whether a measurement's time stamp reaches a control law (the loop and the
    wrappers that delegate to a tracker call it). A regulator's reference is constant, so a stamp would change
    nothing there; the tracking law moves a stale measurement forward in time
    (:meth:`vsplan.control.trajectory_tracking.TrajectoryTrackingIBVS.twist`).
    """
    if measured_at is None or not getattr(ctl, "accepts_stamps", False):
        return ctl.twist(s, k)
    return ctl.twist(s, k, measured_at=measured_at)


def pinv_full_rank(L: ArrayLike) -> Array:
    """Moore-Penrose pseudo-inverse of full-column-rank matrices via the normal equations.

    ``L^+ = (L^T L)^-1 L^T``, computed with one ``solve`` of the 6x6 normal equations instead of an SVD
    (several times cheaper for the (2N, 6) interaction matrices of a few points; exact up to
    ``cond(L)^2 * eps``, i.e. about 1e-10 for the conditions seen with 4 points). Falls back to
    :func:`numpy.linalg.pinv` when the normal matrix is singular.

    Parameters
    ----------
    L : array_like, shape (..., m, n) with m >= n
        A stack of matrices.

    Returns
    -------
    ndarray, shape (..., n, m)
    """
    L = np.asarray(L, dtype=float)
    Lt = L.T if L.ndim == 2 else np.swapaxes(L, -1, -2)  # the same view; .T costs a tenth
    try:
        return np.linalg.solve(Lt @ L, Lt)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(L)


def pinv_damped(L: ArrayLike, d: ArrayLike | None) -> Array:
    r"""The damped least-squares inverse of full-column-rank matrices, ``(L^T L + diag(d))^-1 L^T``.

    .. math:: \mathbf{L}^+_d = (\mathbf{L}^T \mathbf{L} + \mathrm{diag}(\mathbf{d}))^{-1} \mathbf{L}^T

    :func:`pinv_full_rank` itself (bit for bit) when ``d`` is None or zero.

    Parameters
    ----------
    L : array_like, shape (..., m, n) with m >= n
    d : array_like, shape (n,), or None
        The damping (>= 0), in the units of ``L^T L``'s diagonal.

    Returns
    -------
    ndarray, shape (..., n, m)
    """
    if d is None or not np.any(d):
        return pinv_full_rank(L)
    L = np.asarray(L, dtype=float)
    Lt = np.swapaxes(L, -1, -2)
    return np.linalg.solve(Lt @ L + np.diag(np.asarray(d, dtype=float)), Lt)


def check_features(s: ArrayLike, name: str, n: int | None = None, min_points: int = 3) -> Array:
    """Validate an (N, 2) array of image points (px): finite, ``N >= min_points`` (and ``N == n`` if given)."""
    s = np.asarray(s, dtype=float)
    if s.ndim != 2 or s.shape[1] != 2:
        raise InvalidInputError(f"{name} must have shape (N, 2), got {s.shape}")
    if s.shape[0] < min_points:
        raise InvalidInputError(f"{name}: need at least {min_points} points, got {s.shape[0]}")
    if n is not None and s.shape[0] != n:
        raise InvalidInputError(f"{name}: expected {n} points, got {s.shape[0]}")
    if not np.all(np.isfinite(s)):
        raise InvalidInputError(f"{name} contains NaN or inf")
    return s


def check_depths(Z: ArrayLike, name: str, shape: tuple[int, ...]) -> Array:
    """Validate depths (m): the given shape, finite and > 0."""
    Z = np.asarray(Z, dtype=float)
    if Z.shape != shape:
        raise InvalidInputError(f"{name} must have shape {shape}, got {Z.shape}")
    if not np.all(np.isfinite(Z)) or np.any(Z <= 0):
        raise InvalidInputError(f"{name} must be finite and > 0 (m), got min {np.min(Z) if Z.size else 'n/a'}")
    return Z


def check_positive(value: float, name: str) -> float:
    """Validate a finite, strictly positive scalar."""
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise InvalidInputError(f"{name} must be finite and > 0, got {value}")
    return value


class NormalizedCamera:
    """Fast pixel -> normalized conversion with the estimated intrinsics ``K_hat`` (no per-call validation).

    ``(x, y) = ((u - u0) / fx, (v - v0) / fy)``, shape (N, 2) px -> (N, 2).
    """

    def __init__(self, K_hat: ArrayLike) -> None:
        self.K_hat = validate_K(K_hat).copy()
        self._pp = self.K_hat[:2, 2].copy()
        self._inv_f = 1.0 / np.array([self.K_hat[0, 0], self.K_hat[1, 1]])
        self._tiles: dict[int, tuple[Array, Array]] = {}

    def __call__(self, s: Array) -> Array:
        return (s - self._pp) * self._inv_f

    def flat(self, s: Array) -> Array:
        """``self(s).reshape(-1)``, shape (2N,), element for element the same, without broadcasting (twice as fast
        for a few points: the per-frame normalization of the tracking law)."""
        f = s.ravel()
        n = f.shape[0]
        tiles = self._tiles.get(n)
        if tiles is None:
            tiles = self._tiles[n] = (np.tile(self._pp, n // 2), np.tile(self._inv_f, n // 2))
        return (f - tiles[0]) * tiles[1]
