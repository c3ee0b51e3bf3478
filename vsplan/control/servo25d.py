"""2 1/2 D visual servoing (Malis, Chaumette & Boudet 1999), the paper's ref. [11].

The rotation and the depth ratio come from the homography between the current and the desired image of
the planar target (:mod:`vsplan.homography`, Eq. 5-7); no target model is needed, only an estimate
``d*-hat`` of the distance of the plane to the desired camera.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from vsplan.control.base import REGULATOR_GAIN, Array, NormalizedCamera, check_features, check_positive
from vsplan.control.normal_hypotheses import NOISE_FLOOR_PX, NormalHypotheses, PlaneFit, fit_plane_motion
from vsplan.errors import DegenerateGeometryError, InvalidInputError, PointBehindCameraError
from vsplan.geometry import Lw, fast_matrix_to_rotvec
from vsplan.homography import (
    PlanarMotion,
    candidate_depths,
    decompose_homography,
    estimate_homography,
    euclidean_homography,
    homography_4_points,
    motion_with_known_normal,
    normalize_euclidean,
)


def interaction_matrix_25d(x: float, y: float, Z: float, thetau: ArrayLike) -> Array:
    r"""Interaction matrix of the 2.5D error ``e = (x - x*, y - y*, log(Z / Z*), theta u)``, shape (6, 6).

    Malis, Chaumette & Boudet 1999, with ``de/dt = L T``, ``T = (v, w)`` the camera screw in the camera
    frame (m/s, rad/s) and ``(x, y)``, ``Z`` the normalized coordinates and depth (m) of the reference
    point in the current camera::

        L = [[L_v, L_vw], [0, L_w]]
        L_v  = 1/Z [[-1, 0, x], [0, -1, y], [0, 0, -1]]
        L_vw = [[x y, -(1 + x^2), y], [1 + y^2, -x y, -x], [-y, x, 0]]

    the first two rows are those of Eq. (4); the third is ``dZ/dt / Z`` with ``dZ/dt = -v_z - Y w_x + X w_y``;
    ``L_w`` (:func:`vsplan.geometry.Lw`) maps ``w`` to ``d(theta u)/dt`` for ``theta u`` of ``c*Rc`` (the
    current camera's rotation in the desired frame). ``tests/test_control_servo25d.py`` checks it by
    finite differences.
    """
    iz = 1.0 / Z
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = Lw(thetau).tolist()
    return np.array((
        (-iz, 0.0, x * iz, x * y, -(1.0 + x * x), y),
        (0.0, -iz, y * iz, 1.0 + y * y, -x * y, -x),
        (0.0, 0.0, -iz, -y, x, 0.0),
        (0.0, 0.0, 0.0, a00, a01, a02),
        (0.0, 0.0, 0.0, a10, a11, a12),
        (0.0, 0.0, 0.0, a20, a21, a22),
    ))  # fmt: skip


def admissible_motions(H: Array, m_star_h: Array) -> list[PlanarMotion]:
    """The decompositions of ``H`` (:func:`vsplan.homography.decompose_homography`) that put every point
    ``m_star_h`` (N, 3) in front of both cameras (:func:`vsplan.homography.candidate_depths`): two in general."""
    out = []
    for c in decompose_homography(H):
        zg, zc = candidate_depths(c, m_star_h[:, :2])
        if np.all(zg > 0) and np.all(zc > 0):
            out.append(c)
    return out


class Servo25D:
    r"""2.5D visual servoing of a planar target.

    Error (Malis et al. 1999)::

        e = (x - x*, y - y*, log(Z / Z*), theta u)

    for one reference point of the plane, with ``theta u`` of ``c*Rc``. Per frame:

    1. The homography ``H`` between the desired and the current image (Eq. 5-7): the exact four-point one in
       normalized coordinates for four marks (:func:`vsplan.homography.homography_4_points`, compiled),
       :func:`~vsplan.homography.estimate_homography`'s least squares for more, scaled to
       ``cRg + (ctg/d*) n*^T``. The first frame with an admissible decomposition (every point in front of both
       cameras: two in general) starts the hypotheses on the normal.
    2. The motion and the plane normal from the points (:class:`~vsplan.control.normal_hypotheses.NormalHypotheses`):
       per decomposition branch a recursive estimate of the constant ``n*`` (each frame fits ``(cRg, ctg/d*, n*)``
       to the points with the estimate as the prior and weighs what the frame tells of the normal), the branch
       used chosen by the likelihood of its fits. Why: with pixel noise one frame's normal is as good as its
       perspective (undetermined on a small far target), and a desired image measured with noise is no rigid
       view of the plane, so the exact ``H``'s own decomposition follows the noise; the fit is the Euclidean
       homography ``H_fit`` closest to the points, the identity at the pose that matches the desired image best.
    3. The error from ``H_fit``: ``Z / Z* = (H_fit m*)_3``, the reference point's image ``H_fit m*``,
       ``theta u`` of the fitted rotation.

    Until some frame has an admissible decomposition there is no normal: the twist is zero
    (``info["no_normal"]``).

    Law: ``T = -lambda L-hat^-1 e`` with ``L-hat`` of :func:`interaction_matrix_25d` at
    ``Z-hat = (Z / Z*) Z*-hat``, ``Z*-hat = d*-hat / (n*-hat^T m*)``, which gives ``w = -lambda theta u``
    and ``v = -L_v^-1 (lambda e_v + L_vw w)`` (``L-hat`` is block upper triangular and ``L_w theta u =
    theta u``: :meth:`twist` evaluates these two lines, the inverse written out).

    Parameters
    ----------
    s_goal : array_like, shape (N, 2)
        Desired image points (px), ``N >= 4``, on one plane.
    K_hat : array_like, shape (3, 3)
        Estimated intrinsics (px).
    d_star_hat : float
        Estimate of ``d*`` (m).
    lam : float
        Gain (1/s); default :data:`vsplan.control.base.REGULATOR_GAIN` (``servo.gain``'s default).
    reference : int or "centroid"
        The reference point: mark ``j``, or ``"centroid"``: the plane point seen at the centroid of the
        desired image points; its current image is ``H m*`` (a virtual point, central in the image).
    n_prior : array_like, shape (3,)
        Prior plane normal in the goal frame (default: the goal camera's optical axis): the branch used first.
    noise_px : float
        Pixel noise of the measured points (px, std per coordinate; 0 for exact ones), the scale of the fits'
        costs (at least :data:`~vsplan.control.normal_hypotheses.NOISE_FLOOR_PX`).
    """

    def __init__(
        self,
        s_goal: ArrayLike,
        K_hat: ArrayLike,
        d_star_hat: float,
        lam: float = REGULATOR_GAIN,
        reference: int | str = "centroid",
        n_prior: ArrayLike = (0.0, 0.0, 1.0),
        noise_px: float = 0.0,
    ) -> None:
        self.s_goal = check_features(s_goal, "s_goal", min_points=4)
        self._norm = NormalizedCamera(K_hat)
        self.K_hat = self._norm.K_hat
        self.d_star_hat = check_positive(d_star_hat, "d_star_hat")
        self.lam = check_positive(lam, "lam")
        self.noise_px = float(noise_px)
        if not (math.isfinite(self.noise_px) and self.noise_px >= 0.0):
            raise InvalidInputError(f"noise_px must be a finite number >= 0, got {noise_px!r}")
        f = math.sqrt(abs(float(self.K_hat[0, 0] * self.K_hat[1, 1])))
        self._sigma = max(self.noise_px, NOISE_FLOOR_PX) / f  # normalized units
        n_prior = np.asarray(n_prior, dtype=float).reshape(3)
        if not np.all(np.isfinite(n_prior)) or np.linalg.norm(n_prior) == 0:
            raise InvalidInputError("n_prior must be a finite non-zero 3-vector")
        self.n_prior = n_prior / np.linalg.norm(n_prior)
        self.m_star = self._norm(self.s_goal)
        if isinstance(reference, str):
            if reference != "centroid":
                raise InvalidInputError(f"reference must be a mark index or 'centroid', got {reference!r}")
            self.ref_index: int | None = None
            self.m_ref_star = np.append(self.m_star.mean(axis=0), 1.0)
        else:
            j = int(reference)
            if not 0 <= j < self.s_goal.shape[0]:
                raise InvalidInputError(f"reference index {j} out of range for {self.s_goal.shape[0]} points")
            self.ref_index = j
            self.m_ref_star = np.append(self.m_star[j], 1.0)
        self._m_star_h = np.ascontiguousarray(np.column_stack((self.m_star, np.ones(len(self.m_star)))))
        self._four = self.s_goal.shape[0] == 4
        from vsplan.control import _kernels  # numba: the four-point homography compiled (imported with the controller)

        self._kernels = _kernels
        self._m_star_c = np.ascontiguousarray(self.m_star)
        self.reset()

    def reset(self) -> None:
        """Back to no normal (the next admissible frame starts the hypotheses)."""
        self.normals: NormalHypotheses | None = None

    @property
    def n_hat(self) -> Array:
        """The plane normal estimate used (3,), unit, goal frame (the prior before the first admissible frame)."""
        return self.n_prior.copy() if self.normals is None else self.normals.n_hat

    def reference_ended(self, k: int) -> bool:
        """A regulator: the reference is constant."""
        return True

    def _fit(self, s: Array) -> tuple[PlaneFit, Array, bool]:
        """The frame's fit (:class:`~vsplan.control.normal_hypotheses.PlaneFit`), its measured ``H`` (3, 3) and
        whether no decomposition has been admissible yet (then the motion with the prior's normal held)."""
        H = self._homography(s)
        m = self._norm(s)
        if self.normals is not None:
            return self.normals.update(m, H), H, False
        candidates = admissible_motions(H, self._m_star_h)
        if candidates:
            self.normals = NormalHypotheses(candidates, self._m_star_h, m, self._sigma, self.n_prior)
            return self.normals.last, H, False
        held = np.diag([1e30, 1e30])  # the prior's normal held
        start = motion_with_known_normal(H, self.n_prior)
        return fit_plane_motion(start, held, self._m_star_h, m, self._sigma), H, True

    def error(self, s: Array) -> tuple[Array, dict[str, Any]]:
        """The 2.5D error ``e`` (6,) and the quantities it was computed from.

        Raises
        ------
        DegenerateGeometryError
            No homography (three marks collinear, a coordinate not finite).
        """
        fit, H_measured, no_normal = self._fit(s)
        motion = fit.motion
        H = motion.cRg + np.outer(motion.ctg_over_d, motion.n_star)  # the fitted Euclidean homography (Eq. 7)
        (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = H.tolist()
        mx, my, _ = self.m_ref_star.tolist()
        ratio = h20 * mx + h21 * my + h22  # Z / Z* of the reference point: (H m*)_3
        if self.ref_index is None:
            x, y = (h00 * mx + h01 * my + h02) / ratio, (h10 * mx + h11 * my + h12) / ratio
        else:
            x, y = self._norm(s[self.ref_index : self.ref_index + 1])[0].tolist()
        tu = fast_matrix_to_rotvec(motion.gRc)  # theta u of c*Rc
        log_ratio = math.log(ratio) if ratio > 0 else (-math.inf if ratio == 0 else math.nan)
        e = np.array((x - mx, y - my, log_ratio, *tu.tolist()))
        info = {
            "H": H,
            "H_measured": H_measured,
            "degenerate_h": no_normal or not fit.positive,
            "ratio": ratio,
            "x": x,
            "y": y,
            "thetau": tu,
            "n_star": motion.n_star,
            "fit_cost": fit.cost,
            "hypotheses": 0 if self.normals is None else len(self.normals.hypotheses),
        }
        return e, info

    def _compiled(self, s: Array) -> bool:
        """Whether the frame ``s`` takes the compiled four-point path (four marks, a float64 (4, 2) array)."""
        return self._four and type(s) is np.ndarray and s.dtype == np.float64 and s.shape == (4, 2)

    def _homography(self, s: Array) -> Array:
        """The normalized Euclidean homography ``H`` (3, 3) of Eq. (6)-(7) from the current points ``s`` (N, 2) px.

        Four marks: the exact four-point homography in normalized coordinates, compiled
        (:func:`vsplan.control._kernels.homography_normalized`, :func:`~vsplan.control._kernels.scale_and_sign`, bit
        for bit with :func:`vsplan.homography.homography_4_points` and :func:`~vsplan.homography.
        normalize_euclidean`, which take over where the compiled part declines and raise on a degenerate view);
        more marks: :func:`~vsplan.homography.estimate_homography`'s least squares in pixels.

        Raises
        ------
        DegenerateGeometryError
            Three marks collinear, or a coordinate not finite.
        """
        if not self._compiled(s):
            if self._four:
                return normalize_euclidean(homography_4_points(self.m_star, self._norm(s)), self._m_star_h)
            return euclidean_homography(estimate_homography(self.s_goal, s), self.K_hat, self.m_star)
        kern = self._kernels
        G = np.empty((3, 3))
        if not kern.homography_normalized(s, self._norm._pp, self._norm._inv_f, self._m_star_c, G):
            G = homography_4_points(self.m_star, self._norm(s))  # raises DegenerateGeometryError
        H = np.empty((3, 3))
        if not kern.scale_and_sign(G, float(np.linalg.svd(G, compute_uv=False)[1]), self._m_star_h, H):
            H = normalize_euclidean(G, self._m_star_h)
        return H

    def twist(self, s: Array, k: int) -> tuple[Array, dict[str, Any]]:
        """Camera screw ``T = -lambda L-hat^-1 e``.

        Parameters
        ----------
        s : ndarray, shape (N, 2)
            Measured points (px).
        k : int
            Control frame (unused).

        Returns
        -------
        T : ndarray, shape (6,)
            ``(v, w)`` (m/s, rad/s), camera frame; NaN if the homography could not be used.
        info : dict
            ``phase``, ``error`` (6,), ``lambda``, ``Z_hat`` (m) of the reference point, ``ratio``,
            ``thetau``, ``n_star`` (the frame's fitted normal) and ``n_hat`` (the used branch's estimate, for
            ``Z*-hat``), ``H`` (the fitted Euclidean homography), ``H_measured``, ``fit_cost`` (the frame's
            chi-square), ``hypotheses`` (branches left), ``degenerate_h`` (no normal yet, or a fit that puts a
            point behind a camera); ``no_normal`` while no decomposition has been admissible yet.
        """
        try:
            e, info = self.error(s)
        except (DegenerateGeometryError, PointBehindCameraError) as exc:
            return np.full(6, np.nan), {"phase": "regulate", "lambda": self.lam, "failure": str(exc)}
        if self.normals is None:  # no decomposition admissible yet: no normal, no rotation to act on
            info.update({"phase": "regulate", "error": e, "lambda": self.lam, "n_hat": self.n_hat, "no_normal": True})
            return np.zeros(6), info
        n0, n1, n2 = self.n_hat.tolist()
        mx, my, mz = self.m_ref_star.tolist()
        Z_star_hat = self.d_star_hat / (n0 * mx + n1 * my + n2 * mz)
        Z_hat = info["ratio"] * Z_star_hat
        # T = -lambda L^-1 e with L of interaction_matrix_25d, block upper triangular [[L_v, L_vw], [0, L_w]]:
        # (L^-1 e)_w = L_w^-1 theta u = theta u exactly, (L^-1 e)_v = L_v^-1 (e_v - L_vw theta u) with
        # L_v^-1 = Z [[-1, 0, -x], [0, -1, -y], [0, 0, -1]] (the 6x6 solve, written out)
        x, y = info["x"], info["y"]
        e0, e1, e2, t0, t1, t2 = e.tolist()
        r0 = e0 - (x * y * t0 - (1.0 + x * x) * t1 + y * t2)
        r1 = e1 - ((1.0 + y * y) * t0 - x * y * t1 - x * t2)
        r2 = e2 - (-y * t0 + x * t1)
        lz = self.lam * Z_hat
        T = np.array((lz * (r0 + x * r2), lz * (r1 + y * r2), lz * r2, -self.lam * t0, -self.lam * t1, -self.lam * t2))
        info.update({"phase": "regulate", "error": e, "lambda": self.lam, "Z_hat": Z_hat, "n_hat": self.n_hat})
        return T, info
