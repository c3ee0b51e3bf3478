"""2 1/2 D visual servoing (Malis, Chaumette & Boudet 1999), the paper's ref. [11].

The rotation and the depth ratio come from the homography between the current and the desired image of
the planar target (:mod:`vsplan.homography`, Eq. 5-7); no target model is needed, only an estimate
``d*-hat`` of the distance of the plane to the desired camera.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike

from vsplan.camera import InvalidInputError, PointBehindCameraError
from vsplan.control.base import REGULATOR_GAIN, Array, NormalizedCamera, check_features, check_positive
from vsplan.geometry import Lw, fast_matrix_to_rotvec
from vsplan.homography import (
    DegenerateGeometryError,
    PlanarMotion,
    choose_motion,
    estimate_homography,
    euclidean_homography,
    homography_4_points,
    motion_with_known_normal,
    normalize_euclidean,
)

#: The intrinsics of :func:`cv2.decomposeHomographyMat` for a homography in normalized coordinates.
_I3 = np.eye(3)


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


class Servo25D:
    r"""2.5D visual servoing of a planar target.

    Error (Malis et al. 1999)::

        e = (x - x*, y - y*, log(Z / Z*), theta u)

    for one reference point of the plane, with ``theta u`` of ``c*Rc``. From the current and desired
    images: the projective homography ``G`` (Eq. 5), ``H = K_hat^-1 G K_hat`` (Eq. 6) scaled to
    ``cRg + (ctg/d*) n*^T`` (Eq. 7), its decomposition and the documented choice of
    :func:`vsplan.homography.choose_decomposition` (visibility, then the normal closest to a prior: the
    given ``n_prior`` on the first frame, the previous frame's estimate afterwards, since ``n*`` is
    constant in the goal frame). ``Z / Z* = (H m*)_3`` needs no decomposition.

    Law: ``T = -lambda L-hat^-1 e`` with ``L-hat`` of :func:`interaction_matrix_25d` at
    ``Z-hat = (Z / Z*) Z*-hat``, ``Z*-hat = d*-hat / (n*-hat^T m*)``, which gives ``w = -lambda theta u``
    and ``v = -L_v^-1 (lambda e_v + L_vw w)`` (``L-hat`` is block upper triangular and ``L_w theta u =
    theta u``: :meth:`twist` evaluates these two lines, the inverse written out).

    The estimate ``n*-hat`` is only updated while ``|ctg / d*| > t_min`` (the decomposition's normal is
    undefined as the translation vanishes near the goal); until the first update it is ``n_prior``.

    With four points (a square target) the homography is the exact four-point one in normalized coordinates
    (:func:`vsplan.homography.homography_4_points`; least squares would fit them exactly too) and the
    decomposition is chosen on floats (:func:`vsplan.homography.choose_motion`, the same rule); with more
    points, :func:`~vsplan.homography.estimate_homography`'s least squares in pixels.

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
        Prior plane normal in the goal frame (default: the goal camera's optical axis).
    t_min : float
        See above (unitless, ``|t| / d*``).
    """

    def __init__(
        self,
        s_goal: ArrayLike,
        K_hat: ArrayLike,
        d_star_hat: float,
        lam: float = REGULATOR_GAIN,
        reference: int | str = "centroid",
        n_prior: ArrayLike = (0.0, 0.0, 1.0),
        t_min: float = 0.02,
    ) -> None:
        self.s_goal = check_features(s_goal, "s_goal", min_points=4)
        self._norm = NormalizedCamera(K_hat)
        self.K_hat = self._norm.K_hat
        self.d_star_hat = check_positive(d_star_hat, "d_star_hat")
        self.lam = check_positive(lam, "lam")
        self.t_min = float(t_min)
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
        from vsplan.control import _kernels  # numba: the four-point frame compiled (imported with the controller)

        self._kernels = _kernels
        self._m_star_c = np.ascontiguousarray(self.m_star)
        self.reset()

    def reset(self) -> None:
        """Back to the prior normal."""
        self.n_hat = self.n_prior.copy()
        self._n_chosen = self.n_prior.copy()

    def reference_ended(self, k: int) -> bool:
        """A regulator: the reference is constant."""
        return True

    def error(self, s: Array) -> tuple[Array, dict[str, Any]]:
        """The 2.5D error ``e`` (6,) and the quantities it was computed from.

        Raises
        ------
        DegenerateGeometryError, PointBehindCameraError
            No homography / no admissible decomposition.
        """
        if self._four and type(s) is np.ndarray and s.dtype == np.float64 and s.shape == (4, 2):
            H, motion = self._four_point_motion(s)
        else:
            if self._four:
                H = normalize_euclidean(homography_4_points(self.m_star, self._norm(s)), self._m_star_h)
            else:
                H = euclidean_homography(estimate_homography(self.s_goal, s), self.K_hat, self.m_star)
            motion = choose_motion(H, self._m_star_h, self._n_chosen)
        if motion is not None:
            self._n_chosen = motion.n_star
            degenerate = False
        else:
            # H is (numerically) a rotation, i.e. near the goal: the normal is unobservable.
            motion = motion_with_known_normal(H, self.n_hat)
            degenerate = True
        t0, t1, t2 = motion.ctg_over_d.tolist()
        if not degenerate and math.sqrt(t0 * t0 + t1 * t1 + t2 * t2) > self.t_min:
            self.n_hat = motion.n_star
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
            "degenerate_h": degenerate,
            "ratio": ratio,
            "x": x,
            "y": y,
            "thetau": tu,
            "n_star": motion.n_star,
        }
        return e, info

    def _four_point_motion(self, s: Array) -> tuple[Array, PlanarMotion | None]:
        """``H`` and :func:`~vsplan.homography.choose_motion` of it for four marks ``s`` (4, 2) px: the reference's
        floats compiled (:func:`vsplan.control._kernels.homography_normalized`, :func:`~vsplan.control._kernels.
        scale_and_sign`, :func:`~vsplan.control._kernels.choose_candidate`, bit for bit) around numpy's singular
        value and OpenCV's decomposition; where the compiled part declines (a degenerate view), the reference
        functions themselves (which raise)."""
        kern = self._kernels
        G = np.empty((3, 3))
        if not kern.homography_normalized(s, self._norm._pp, self._norm._inv_f, self._m_star_c, G):
            G = homography_4_points(self.m_star, self._norm(s))  # raises DegenerateGeometryError
        H = np.empty((3, 3))
        if not kern.scale_and_sign(G, float(np.linalg.svd(G, compute_uv=False)[1]), self._m_star_h, H):
            H = normalize_euclidean(G, self._m_star_h)
        n, Rs, ts, ns = cv2.decomposeHomographyMat(H, _I3)
        normal = np.empty(3)
        best = kern.choose_candidate(Rs, ts, ns, self._m_star_h, self._n_chosen, normal) if n > 0 else -1
        if best >= 0:
            return H, PlanarMotion(Rs[best], ts[best].reshape(3), normal)
        return H, choose_motion(H, self._m_star_h, self._n_chosen)  # None, or raises PointBehindCameraError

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
            ``thetau``, ``n_star`` (chosen candidate), ``n_hat`` (normal used for ``Z*-hat``), ``H``.
        """
        try:
            e, info = self.error(s)
        except (DegenerateGeometryError, PointBehindCameraError) as exc:
            return np.full(6, np.nan), {"phase": "regulate", "lambda": self.lam, "failure": str(exc)}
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
