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

from vsplan.control.base import REGULATOR_GAIN, Array, NormalizedCamera, check_features, check_positive
from vsplan.errors import DegenerateGeometryError, InvalidInputError, PointBehindCameraError
from vsplan.geometry import Lw, fast_matrix_to_rotvec, rotvec_to_matrix
from vsplan.homography import (
    PlanarMotion,
    candidate_depths,
    choose_motion,
    decompose_homography,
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


#: How far (rad) the normal of one solution of Eq. (7) must have moved, and at least 3 times as far as the other's,
#: before the other is taken as the plane's (:class:`Servo25D`): 0.1 rad = 5.7 deg.
NORMAL_DRIFT_RAD = 0.1


def admissible_motions(H: Array, m_star_h: Array) -> list[PlanarMotion]:
    """The decompositions of ``H`` (:func:`vsplan.homography.decompose_homography`) that put every point
    ``m_star_h`` (N, 3) in front of both cameras (:func:`vsplan.homography.candidate_depths`): two in general."""
    out = []
    for c in decompose_homography(H):
        zg, zc = candidate_depths(c, m_star_h[:, :2])
        if np.all(zg > 0) and np.all(zc > 0):
            out.append(c)
    return out


def fit_motion_to_points(motion: PlanarMotion, m_star_h: Array, m: Array, iterations: int = 3) -> PlanarMotion:
    r"""The motion ``(cRg, ctg/d*)`` with the plane normal held at ``motion.n_star`` that best reprojects the points.

    Gauss-Newton on the 6 parameters of ``H = cRg + (ctg / d*) n*^T`` (Eq. 7, ``n*`` fixed), from ``motion``,
    minimizing the transfer error in normalized coordinates,

    .. math:: \min_{\mathbf{R}, \mathbf{t}} \sum_j \left\lVert \pi\!\left((\mathbf{R} + \mathbf{t}\,
              \mathbf{n}^{*T}) \mathbf{m}^*_j\right) - \mathbf{m}_j \right\rVert^2,
              \qquad \pi(\mathbf{p}) = (p_1 / p_3,\ p_2 / p_3),

    with ``R <- exp([delta_w]x) R``, ``t <- t + delta_t``. Four points give 8 equations for 6 unknowns: unlike the
    exact four-point homography (8 parameters), the fit is a Euclidean homography of the plane ``n*``, so a
    desired image measured with noise (no rigid motion of the plane reproduces it exactly) still has a pose where
    the fit is the identity, the one that matches it best. For a consistent pair (exact projections, the true
    normal) the fit is the exact homography's own motion.

    Parameters
    ----------
    motion : PlanarMotion
        Start, and the normal ``n*`` (unit, goal frame) held fixed.
    m_star_h : ndarray, shape (N, 3)
        Homogeneous normalized desired points.
    m : ndarray, shape (N, 2)
        Normalized current points.
    iterations : int
        Gauss-Newton steps.

    Returns
    -------
    PlanarMotion
        The fitted ``cRg`` (3, 3), ``ctg / d*`` (3,), and ``n*``.
    """
    n = motion.n_star
    R, t = motion.cRg.copy(), motion.ctg_over_d.copy()
    nd = m_star_h @ n  # (N,) n*^T m*_j
    N = m.shape[0]
    for _ in range(iterations):
        q = m_star_h @ R.T  # (N, 3) R m*_j
        p = q + nd[:, None] * t
        iz = 1.0 / p[:, 2]
        u, v = p[:, 0] * iz, p[:, 1] * iz
        r = np.empty(2 * N)
        r[0::2], r[1::2] = u - m[:, 0], v - m[:, 1]
        # d pi / d p (2x3 per point) times d p / d(delta_w, delta_t) = [-[R m*]x, (n^T m*) I]
        dp = np.zeros((N, 3, 6))
        dp[:, 0, 1], dp[:, 0, 2] = q[:, 2], -q[:, 1]
        dp[:, 1, 0], dp[:, 1, 2] = -q[:, 2], q[:, 0]
        dp[:, 2, 0], dp[:, 2, 1] = q[:, 1], -q[:, 0]
        dp[:, 0, 3] = dp[:, 1, 4] = dp[:, 2, 5] = nd
        J = np.empty((2 * N, 6))
        J[0::2] = iz[:, None] * (dp[:, 0] - u[:, None] * dp[:, 2])
        J[1::2] = iz[:, None] * (dp[:, 1] - v[:, None] * dp[:, 2])
        delta = np.linalg.lstsq(J, -r, rcond=None)[0]
        R = rotvec_to_matrix(delta[:3]) @ R
        t = t + delta[3:]
    return PlanarMotion(R, t, n.copy())


class Servo25D:
    r"""2.5D visual servoing of a planar target.

    Error (Malis et al. 1999)::

        e = (x - x*, y - y*, log(Z / Z*), theta u)

    for one reference point of the plane, with ``theta u`` of ``c*Rc``. Per frame:

    1. The homography ``H`` between the desired and the current image (Eq. 5-7): the exact four-point one in
       normalized coordinates for four marks (:func:`vsplan.homography.homography_4_points`, compiled),
       :func:`~vsplan.homography.estimate_homography`'s least squares for more, scaled to
       ``cRg + (ctg/d*) n*^T``.
    2. The plane normal ``n*-hat`` (constant in the goal frame). The first frame's decomposition leaves the
       admissible candidates (every point in front of both cameras: two in general). Each is followed by the
       closest admissible candidate of later frames; the true normal stays, the other solution moves with the
       camera, so once one has moved by :data:`NORMAL_DRIFT_RAD` and at least 3 times as far as the other, the
       other is kept (until then the one closest to ``n_prior``). ``n*-hat`` is the mean of the kept
       hypothesis' candidate normals weighted by ``|ctg/d*|^2`` (the normal is observed in proportion to the
       translation; frames with ``|ctg/d*| <= t_min`` add nothing), so near the goal, where noise decides the
       decomposition's normal, the estimate stays what the motion measured.
    3. The motion ``(cRg, ctg/d*)`` fitted to the points with the normal held at ``n*-hat``
       (:func:`fit_motion_to_points`, from :func:`~vsplan.homography.motion_with_known_normal`), and the error
       from that Euclidean homography ``H_fit``: ``Z / Z* = (H_fit m*)_3``, the reference point's image
       ``H_fit m*``. Why: a desired image measured with noise is no rigid view of the plane; the exact
       four-point ``H`` is then never a rotation-free identity and its decomposition near the goal follows the
       noise (no candidate may be admissible at all), while ``H_fit`` is the identity at the pose that matches
       the desired image best.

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
        Prior plane normal in the goal frame (default: the goal camera's optical axis).
    t_min : float
        Smallest ``|ctg / d*|`` (unitless) whose decomposition adds to ``n*-hat`` (see above).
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
        self._hypotheses: list[Array] | None = None  # the admissible normals of the first frame
        self._drift: list[float] = []
        self._sums: list[Array] = []
        self._chosen: int | None = None

    def reference_ended(self, k: int) -> bool:
        """A regulator: the reference is constant."""
        return True

    def error(self, s: Array) -> tuple[Array, dict[str, Any]]:
        """The 2.5D error ``e`` (6,) and the quantities it was computed from.

        Raises
        ------
        DegenerateGeometryError
            No homography (three marks collinear, a coordinate not finite).
        """
        H_measured = self._homography(s)
        degenerate = self._update_normal(s, H_measured)
        motion = self._fitted_motion(s, H_measured)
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
            "degenerate_h": degenerate,
            "ratio": ratio,
            "x": x,
            "y": y,
            "thetau": tu,
            "n_star": motion.n_star,
        }
        return e, info

    def _fitted_motion(self, s: Array, H: Array) -> PlanarMotion:
        """:func:`fit_motion_to_points` from :func:`~vsplan.homography.motion_with_known_normal` of ``H`` at ``n*-hat``
        (step 3 of the class docstring); on four marks compiled (:func:`vsplan.control._kernels.
        motion_with_known_normal`, :func:`~vsplan.control._kernels.fit_motion_to_points`: the same steps, equal to
        rounding), the reference where the compiled part declines (a non-finite entry)."""
        m = self._norm(s)
        if self._compiled(s):
            kern = self._kernels
            R, t, n = np.empty((3, 3)), np.empty(3), np.empty(3)
            if kern.motion_with_known_normal(H, self.n_hat, R, t, n) and kern.fit_motion_to_points(
                R, t, n, self._m_star_h, m, 3
            ):
                return PlanarMotion(R, t, n)
        return fit_motion_to_points(motion_with_known_normal(H, self.n_hat), self._m_star_h, m)

    def _update_normal(self, s: Array, H: Array) -> bool:
        """Update ``n*-hat`` from the decomposition of ``H`` (see the class docstring); True where the
        decomposition gave no admissible candidate with a defined normal."""
        if self._hypotheses is None:
            self._hypotheses = [c.n_star for c in admissible_motions(H, self._m_star_h)]
            self._drift = [0.0] * len(self._hypotheses)
            self._sums = [np.zeros(3) for _ in self._hypotheses]
            if len(self._hypotheses) == 1:
                self._chosen = 0
        if not self._hypotheses:
            self._hypotheses = None  # nothing admissible yet: the next frame's decomposition starts them
            return True
        if self._chosen is None:
            return self._compare_hypotheses(s, H)
        try:
            cand = self._decomposition(s, H, self.n_hat)
        except PointBehindCameraError:
            cand = None  # no admissible candidate: H's noise exceeds what its translation tells of the normal
        if cand is None:
            return True
        self._accumulate(self._chosen, cand)
        return False

    def _compare_hypotheses(self, s: Array, H: Array) -> bool:
        """While two normals are admissible: follow each with its closest admissible candidate, accumulate how far
        that candidate's normal has moved from it, and keep the one that stays (``n*`` is constant in the goal
        frame; the other solution of Eq. 7 moves with the camera) once the other has moved by
        :data:`NORMAL_DRIFT_RAD` and at least 3 times as far; until then the one closest to ``n_prior``."""
        degenerate = True
        for i, hyp in enumerate(self._hypotheses):  # type: ignore[arg-type]
            try:
                cand = self._decomposition(s, H, hyp)
            except PointBehindCameraError:
                cand = None
            if cand is None:
                continue
            degenerate = False
            cos = float(np.clip(cand.n_star @ hyp, -1.0, 1.0))
            self._drift[i] = max(self._drift[i], math.acos(cos))
            self._accumulate(i, cand)
        d = self._drift
        if max(d) > NORMAL_DRIFT_RAD and max(d) >= 3.0 * min(d):
            self._chosen = int(np.argmin(d))
            self._sum_to_estimate(self._chosen)
        else:
            prior = self.n_prior
            best = max(range(len(self._hypotheses)), key=lambda i: float(self._hypotheses[i] @ prior))  # type: ignore[index]
            self._sum_to_estimate(best)
        return degenerate

    def _accumulate(self, i: int, cand: PlanarMotion) -> None:
        """Add the candidate's normal to hypothesis ``i``'s sum, weighted by ``|ctg / d*|^2`` (the normal of Eq. 7
        is observed in proportion to the translation), while ``|ctg / d*| > t_min``."""
        t0, t1, t2 = cand.ctg_over_d.tolist()
        t2n = t0 * t0 + t1 * t1 + t2 * t2
        if math.sqrt(t2n) > self.t_min:
            self._sums[i] = self._sums[i] + t2n * cand.n_star
            if self._chosen == i:
                self._sum_to_estimate(i)

    def _sum_to_estimate(self, i: int) -> None:
        """``n*-hat`` from hypothesis ``i``'s weighted sum (its first normal while the sum is empty)."""
        total = self._sums[i]
        norm = float(np.linalg.norm(total))
        self.n_hat = total / norm if norm > 0 else self._hypotheses[i].copy()  # type: ignore[index]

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

    def _decomposition(self, s: Array, H: Array, prior: Array) -> PlanarMotion | None:
        """:func:`~vsplan.homography.choose_motion` of ``H`` with the previous frame's normal as the prior (on four
        marks the choice compiled, :func:`vsplan.control._kernels.choose_candidate`, bit for bit around OpenCV's
        decomposition); None where no candidate has a defined normal.

        Raises
        ------
        PointBehindCameraError
            No candidate puts every point in front of both cameras.
        """
        if not self._compiled(s):
            return choose_motion(H, self._m_star_h, prior)
        n, Rs, ts, ns = cv2.decomposeHomographyMat(H, _I3)
        normal = np.empty(3)
        best = self._kernels.choose_candidate(Rs, ts, ns, self._m_star_h, prior, normal) if n > 0 else -1
        if best >= 0:
            return PlanarMotion(Rs[best], ts[best].reshape(3), normal)
        return choose_motion(H, self._m_star_h, prior)  # None, or raises PointBehindCameraError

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
            ``thetau``, ``n_star`` and ``n_hat`` (the normal estimate, used in the fit and for ``Z*-hat``), ``H``
            (the fitted Euclidean homography), ``H_measured``, ``degenerate_h`` (no admissible decomposition this
            frame); ``no_normal`` while no decomposition has been admissible yet.
        """
        try:
            e, info = self.error(s)
        except (DegenerateGeometryError, PointBehindCameraError) as exc:
            return np.full(6, np.nan), {"phase": "regulate", "lambda": self.lam, "failure": str(exc)}
        if self._hypotheses is None:  # no decomposition admissible yet: no normal, no rotation to act on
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
