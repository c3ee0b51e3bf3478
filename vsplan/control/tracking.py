"""Image-based tracking of the planned image trajectories, Mezouar & Chaumette 2000, sec. 4 (Eq. 14-16).

The planned method without the repulsive potential is this same controller on a plan computed with
``repulsion=False``: there is no separate class.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from vsplan.camera import InvalidInputError, interaction_matrix
from vsplan.control.base import Array, NormalizedCamera, check_depths, check_positive, pinv_full_rank
from vsplan.planning.result import PlanResult


class TrajectoryTrackingIBVS:
    r"""Track planned image trajectories ``s*_k`` with the task function of Eq. (14)-(16).

    Task function and law (sec. 4)::

        e = L-hat^+ (s - s*(t))                                            (14)
        T = -lambda e - de/dt,  de/dt = -L-hat^+ ds*/dt                    (15), (16)
        T = -lambda L-hat^+ (s_k - s*_k) + L-hat^+ (s*_k - s*_{k-1}) / dt   (discretized)

    with ``L-hat = L(s*_k, Z*_k)`` (Eq. 4) evaluated at the *current desired* point of the trajectory
    (known target: the planned depths ``Z*_k``; planar target: ``Z*_k = rho_k * d*-hat``, Eq. 8-9).
    ``s`` and ``s*`` are converted to normalized coordinates with the estimated intrinsics ``K_hat``; the
    error, ``L-hat`` and the feed-forward are all computed in normalized coordinates.

    After the reference has reached its last sample, servoing continues on the constant final reference
    with the gain ``lam_final`` and no feed-forward (sec. 5: "servoing is prolonged with a small gain and
    a constant reference") until the loop declares convergence.

    **Time parameterisation of the plan** (the paper leaves it open; the plan is a sequence of samples, not
    a trajectory in time). Exactly one of:

    * ``plan_dt`` (default: the control period ``dt``): the reference advances one plan sample every
      ``plan_dt`` seconds; between samples it is interpolated linearly in pixels (and depths). With
      ``plan_dt == dt`` frame ``k`` uses plan sample ``k`` exactly, which is the paper's discretization.
    * ``max_speed_px_s``: the path is re-parameterized by its image arc length, measured as the
      displacement of the *fastest* point, ``c_i = sum_{l <= i} max_j |s*_{l,j} - s*_{l-1,j}|`` (px), and
      traversed at the constant rate ``max_speed_px_s``. No image point of the reference then moves faster
      than ``max_speed_px_s`` px/s, whatever the step lengths ``epsilon_k`` of the planner were.

    The reference at every control frame ``0 .. K_end`` (``K_end`` = frame where the reference reaches its
    last sample) is resampled once at construction, and ``L-hat^+`` and the feed-forward term are
    precomputed for every frame (they depend only on the reference), so :meth:`twist` costs two small
    matrix-vector products. ``L-hat^+`` is computed from the normal equations
    (:func:`vsplan.control.base.pinv_full_rank`).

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
        reference makes over the period the twist is applied (no one-frame lag: the tracking error of the
        linearized loop then obeys ``e_{k+1} = (1 - lambda dt) e_k`` even where the reference accelerates;
        not the paper's). ``"none"`` (or False): pure feedback, for comparison.
    plan_dt : float, optional
        Seconds per plan sample (see above). Default ``dt``.
    max_speed_px_s : float, optional
        Arc-length re-parameterization at this image speed (px/s). Exclusive with ``plan_dt``.

    Attributes
    ----------
    K_end : int
        Control frame at which the reference reaches its last sample.
    s_ref : ndarray, shape (K_end + 1, N, 2)
        The reference at every control frame (px).
    Z_ref : ndarray, shape (K_end + 1, N)
        Its depths (m).
    """

    def __init__(
        self,
        s_star: ArrayLike,
        Z_star: ArrayLike,
        K_hat: ArrayLike,
        dt: float,
        lam: float = 1.0,
        lam_final: float = 0.5,
        feedforward: bool | str = True,
        plan_dt: float | None = None,
        max_speed_px_s: float | None = None,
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
        if feedforward is True:
            feedforward = "backward"
        elif feedforward is False:
            feedforward = "none"
        if feedforward not in ("backward", "forward", "none"):
            raise InvalidInputError(f"feedforward must be 'backward', 'forward' or 'none', got {feedforward!r}")
        self.feedforward = str(feedforward)
        if plan_dt is not None and max_speed_px_s is not None:
            raise InvalidInputError("give plan_dt or max_speed_px_s, not both")
        self.plan_dt = self.dt if plan_dt is None else check_positive(plan_dt, "plan_dt")
        self.max_speed_px_s = None if max_speed_px_s is None else check_positive(max_speed_px_s, "max_speed_px_s")
        self._norm = NormalizedCamera(K_hat)
        self.K_hat = self._norm.K_hat
        self.n_points = int(s_star.shape[1])

        u = self._reference_parameter(s_star)  # fractional plan index at each control frame
        self.K_end = int(u.shape[0] - 1)
        self.ref_index = u
        i0 = np.minimum(np.floor(u).astype(int), s_star.shape[0] - 1)
        i1 = np.minimum(i0 + 1, s_star.shape[0] - 1)
        f = (u - i0)[:, None, None]
        self.s_ref = (1.0 - f) * s_star[i0] + f * s_star[i1]
        self.Z_ref = (1.0 - f[:, :, 0]) * Z_star[i0] + f[:, :, 0] * Z_star[i1]
        if self.max_speed_px_s is None and self.plan_dt == self.dt:
            self.s_ref = s_star.copy()  # exact samples, no interpolation round-off
            self.Z_ref = Z_star.copy()

        # L-hat = L(s*_k, Z*_k) (Eq. 4) and its pseudo-inverse at every control frame.
        n_frames, n = self.s_ref.shape[0], self.n_points
        self.x_ref = self._norm(self.s_ref.reshape(-1, 2)).reshape(n_frames, n, 2)
        L = interaction_matrix(self.x_ref.reshape(-1, 2), self.Z_ref.reshape(-1)).reshape(n_frames, 2 * n, 6)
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
        self._flat_ref = self.x_ref.reshape(n_frames, 2 * n)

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
            ``max_speed_px_s``).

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
        return cls(plan.features, Z, K_hat, dt, **kwargs)

    def _reference_parameter(self, s_star: Array) -> Array:
        """Fractional plan index ``u_k`` at every control frame ``k = 0 .. K_end``, shape (K_end + 1,)."""
        steps = s_star.shape[0]
        if steps == 1:
            return np.zeros(1)
        if self.max_speed_px_s is None:
            ratio = self.dt / self.plan_dt
            k_end = math.ceil((steps - 1) / ratio - 1e-9)
            return np.minimum(np.arange(k_end + 1) * ratio, steps - 1.0)
        seg = np.linalg.norm(np.diff(s_star, axis=0), axis=2).max(axis=1)  # (steps-1,) px, fastest point
        arc = np.concatenate(([0.0], np.cumsum(seg)))
        if arc[-1] <= 0:
            return np.zeros(1)
        keep = np.concatenate(([True], seg > 0))  # strictly increasing abscissa for np.interp
        k_end = math.ceil(arc[-1] / (self.max_speed_px_s * self.dt) - 1e-9)
        c = np.minimum(np.arange(k_end + 1) * self.max_speed_px_s * self.dt, arc[-1])
        return np.interp(c, arc[keep], np.arange(steps, dtype=float)[keep])

    def reset(self) -> None:
        """Stateless: the reference is indexed by the frame number."""

    def reference_ended(self, k: int) -> bool:
        """True from the frame where the reference reaches its last sample (``k >= K_end``)."""
        return k >= self.K_end

    def twist(self, s: Array, k: int) -> tuple[Array, dict[str, Any]]:
        """Camera screw at frame ``k`` (discretized Eq. 15-16).

        Parameters
        ----------
        s : ndarray, shape (N, 2)
            Measured points (px).
        k : int
            Control frame (time ``k * dt``).

        Returns
        -------
        T : ndarray, shape (6,)
            ``(v, w)`` in the camera frame (m/s, rad/s).
        info : dict
            ``phase`` ("track" up to ``K_end``, then "final"), ``s_star`` (N, 2) px, ``error`` (2N,) the
            normalized error ``x - x*_k``, ``lambda``, ``ref_index`` (fractional plan index),
            ``feedforward`` (6,) the feed-forward screw actually added.
        """
        tracking = k <= self.K_end
        kk = k if tracking else self.K_end
        e = (self._norm(s)).reshape(-1) - self._flat_ref[kk]
        P = self.L_pinv[kk]
        if tracking:
            lam = self.lam
            ff = self.ff[kk]
            T = ff - lam * (P @ e)
        else:
            lam = self.lam_final
            ff = np.zeros(6)
            T = -lam * (P @ e)
        info = {
            "phase": "track" if tracking else "final",
            "s_star": self.s_ref[kk],
            "error": e,
            "lambda": lam,
            "ref_index": float(self.ref_index[kk]),
            "feedforward": ff,
        }
        return T, info
