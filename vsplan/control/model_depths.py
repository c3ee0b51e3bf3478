r"""Depths of a known planar target's marks measured in the current image, for the tracking law's ``L-hat``.

**Why.** The tracking law (Eq. 14-16) is stable while the loop matrix ``L-hat^+ L`` has eigenvalues with
positive real parts. A known-target plan (sec. 2) gives ``L-hat = L(s*_k, Z*_k)`` the depths of the model at
the planned poses, which come from a pose estimated with ``K_hat``: with a wrong ``K_hat`` the depth *ratios*
``Z*_ki / Z*_kj`` are wrong. On small targets the columns of ``L`` for ``v_x`` and ``omega_y`` (and ``v_y``,
``omega_x``) are nearly parallel and told apart only by the perspective, i.e. by the depth ratios, so a few
per cent give ``L-hat^+ L`` an eigenvalue with a negative real part. A uniform scale of the depths does not
(``L(x, Z / c) = L(x, Z) diag(c I_3, I_3)``, whose inverse has positive eigenvalues).

**What is measured.** The marks lie in a plane ``pi`` of the model; with ``(a_j, b_j)`` their coordinates in
an orthonormal basis of that plane and ``cMpi = [r_1 r_2 r_3 | t]`` the plane frame in the camera, the
image ``p_j`` (pixels) of mark ``j`` is

.. math::

   \mu_j\, \bar{\mathbf{p}}_j = \mathbf{G}\, (a_j, b_j, 1)^T, \qquad
   \mathbf{G} = \lambda\, \mathbf{K} [\mathbf{r}_1\ \mathbf{r}_2\ \mathbf{t}] \qquad (5)

(the model-to-image homography, Eq. 5 with the model plane in place of the desired image). The third row of
any intrinsic matrix ``K`` is ``(0, 0, 1)``, so the third row of ``G`` is ``lambda (r_1z, r_2z, t_z)`` and

.. math::

   Z_j = \mathbf{r}_{1z} a_j + \mathbf{r}_{2z} b_j + t_z = \mu_j / \lambda,
   \qquad \mu_j = \mathbf{G}_{3,:} (a_j, b_j, 1)^T :

the depth ratios ``mu_i / mu_j`` follow from the image and the model alone, **whatever the intrinsics**. The
scale ``lambda`` is the only part that needs ``K``: with ``K_hat``, ``lambda-hat = sqrt(||c_1|| ||c_2||)`` of
the columns ``c_1, c_2`` of ``K_hat^-1 G`` (exact with ``K_hat = K``; with a wrong focal length a uniform
scale of the depths, harmless as above). ``G`` is :func:`vsplan.homography.homography_4_points` for four marks
(exact), the least squares of :func:`vsplan.homography.estimate_homography` for more. Measured effect:
docs/DESIGN.md, hazards (``tests/test_model_depths.py``).

**Where the image does not determine them.** With pixel noise of standard deviation ``sigma`` per coordinate
the measured depths' errors are, to first order, ``delta log Z = J delta p`` with ``J = d log Z / d p``
(4 x 2N, by finite differences of the closed form): a log-depth's standard deviation is
``sigma_j = sigma ||J_j||``. On a small target far away the perspective that tells the tilt (the third row of
``G``) is weak and ``||J_j||`` is large (1.5-6 per px on the 50-120 mm targets at 0.7-0.8 m that were lost
under 0.3-0.4 px of noise, against 0.2-0.3 on converging scenes: docs/DESIGN.md, hazards), so the depths jump
by 30-70 % frame to frame and ``L-hat^+ L`` takes negative eigenvalues. Depths whose largest ``sigma_j``
exceeds :data:`DEPTH_STD_MAX` are not used (:meth:`ModelPlaneDepths.determined`; the tracking law falls back
to the plan's, exact with ``K_hat = K``). ``sigma`` is the noise measured while the desired image was taught
(:class:`vsplan.teach.TaughtView`); with exact measurements (``sigma = 0``) every measurement is used.

Unlike an observer of the image motion (:mod:`vsplan.control.depth_observer`), the measurement has no memory
and uses no commanded velocity: a push or any motion the twist did not command cannot bias it, and it needs
no motion to be right. This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.errors import DegenerateGeometryError, InvalidInputError
from vsplan.homography import estimate_homography, homography_4_points

#: Largest out-of-plane spread of the model, relative to its in-plane extent, accepted as planar (the
#: smallest singular value of the centred model points over the largest).
PLANAR_TOL = 1e-6

#: Largest predicted standard deviation of a measured log-depth (relative depth error) for the measurement to be
#: used: the measurement is there to correct the plan's depth ratios where ``K_hat`` is wrong (1-3 % off under
#: 20 % intrinsics error, docs/DESIGN.md), and one noisier than the error it corrects makes ``L-hat`` worse.
DEPTH_STD_MAX = 0.03

#: Step of the finite differences of ``log Z`` in the pixels (px): 1e-6 of a coordinate of a few hundred px,
#: far above the closed form's rounding (1e-13 relative) and far below its curvature's scale (the noise, ~0.1 px).
_FD_STEP_PX = 1e-4


def plane_coordinates(model_points: ArrayLike) -> Array:
    """Coordinates ``(a_j, b_j)`` of coplanar model points in an orthonormal basis of their plane, shape (N, 2).

    Parameters
    ----------
    model_points : array_like, shape (N, 3)
        The marks in the object frame (m), ``N >= 4``, coplanar, no three collinear.

    Raises
    ------
    InvalidInputError
        Fewer than 4 points, not finite, or not coplanar (relative spread above :data:`PLANAR_TOL`).
    """
    oP = np.asarray(model_points, dtype=float)
    if oP.ndim != 2 or oP.shape[1] != 3 or oP.shape[0] < 4 or not np.all(np.isfinite(oP)):
        raise InvalidInputError(f"model_points must be finite, shape (N >= 4, 3), got {oP.shape}")
    _, sv, Vt = np.linalg.svd(oP - oP.mean(axis=0))
    if not (sv[1] > 0 and sv[2] <= PLANAR_TOL * sv[0]):
        raise InvalidInputError(f"model_points are not coplanar (singular values {sv.tolist()})")
    return (oP - oP.mean(axis=0)) @ Vt[:2].T


def is_planar(model_points: ArrayLike) -> bool:
    """True if :func:`plane_coordinates` accepts ``model_points`` (N >= 4 coplanar, finite points)."""
    try:
        plane_coordinates(model_points)
    except InvalidInputError:
        return False
    return True


class ModelPlaneDepths:
    r"""Depths of the marks of a known planar model in the current image (module docstring, Eq. 5).

    Parameters
    ----------
    model_points : array_like, shape (N, 3)
        The marks in the object frame (m), coplanar, ``N >= 4``.
    K_hat : array_like, shape (3, 3)
        Estimated intrinsics (px): they fix the depths' common scale only.
    noise_px : float
        Standard deviation of the measured pixels (px, per coordinate), e.g. :attr:`vsplan.teach.TaughtView.
        noise_px`; 0 for exact measurements (every measurement used).

    Raises
    ------
    InvalidInputError
        A model that is not planar, a ``K_hat`` that is not a finite (3, 3) matrix, ``noise_px`` not finite >= 0.
    """

    def __init__(self, model_points: ArrayLike, K_hat: ArrayLike, noise_px: float = 0.0) -> None:
        self.ab = plane_coordinates(model_points)
        self.ab_h = np.column_stack((self.ab, np.ones(len(self.ab))))
        K_hat = np.asarray(K_hat, dtype=float)
        if K_hat.shape != (3, 3) or not np.all(np.isfinite(K_hat)):
            raise InvalidInputError(f"K_hat must be a finite (3, 3) matrix, got shape {K_hat.shape}")
        self.K_hat_inv = np.linalg.inv(K_hat)
        if not (math.isfinite(noise_px) and noise_px >= 0):
            raise InvalidInputError(f"noise_px must be finite and >= 0, got {noise_px}")
        self.noise_px = float(noise_px)

    def depths(self, s: ArrayLike) -> Array | None:
        r"""``Z_j = mu_j / lambda-hat`` (m), shape (N,), of the marks seen at the pixels ``s`` (N, 2).

        None when a mark is not measured (a NaN row: four correspondences are needed), the marks do not
        determine a homography, a depth is not > 0, or the noise leaves the depths undetermined
        (:meth:`determined`): the caller keeps the plan's depths then.
        """
        Z = self._measure(s)
        if Z is None or (self.noise_px > 0 and self.log_depth_std(s, Z) > DEPTH_STD_MAX):
            return None
        return Z

    def log_depth_std(self, s: ArrayLike, Z: Array | None = None) -> float:
        r"""Largest predicted standard deviation of the measured ``log Z_j`` under the pixel noise (module docstring).

        .. math:: \sigma_j = \sigma \left\lVert \frac{\partial \log Z_j}{\partial \mathbf{p}} \right\rVert,
                  \qquad \max_j \sigma_j

        by forward differences of :meth:`depths`' closed form (``2N`` more homographies; four marks: compiled,
        :func:`vsplan.control._kernels.model_log_depth_std`). ``s`` (N, 2) px; ``Z`` (N,) m its depths if already
        measured. 0 with ``noise_px = 0``; inf where the image or a perturbed one gives no depths.
        """
        if self.noise_px == 0:
            return 0.0
        s = np.asarray(s, dtype=float)
        if s.shape == (4, 2) == self.ab.shape and Z is None:
            from vsplan.control import _kernels  # numba: imported with the first use

            return float(_kernels.model_log_depth_std(self.ab, np.ascontiguousarray(s), self.K_hat_inv,
                                                      self.noise_px, _FD_STEP_PX))  # fmt: skip
        Z0 = self._measure(s) if Z is None else Z
        if Z0 is None:
            return math.inf
        logZ0, flat = np.log(Z0), s.ravel()
        sq = np.zeros(len(Z0))
        for i in range(flat.size):
            p = flat.copy()
            p[i] += _FD_STEP_PX
            Zi = self._measure(p.reshape(s.shape))
            if Zi is None:
                return math.inf
            sq += ((np.log(Zi) - logZ0) / _FD_STEP_PX) ** 2
        return self.noise_px * math.sqrt(float(sq.max()))

    def determined(self, s: ArrayLike) -> bool:
        """True where the image ``s`` (N, 2) px determines the depths: :meth:`log_depth_std` <= :data:`DEPTH_STD_MAX`
        (always with exact measurements, ``noise_px = 0``)."""
        return self.noise_px == 0 or self.log_depth_std(s) <= DEPTH_STD_MAX

    def _measure(self, s: ArrayLike) -> Array | None:
        """The depths of the closed form (module docstring), shape (N,) m, or None (:meth:`depths`, ungated)."""
        s = np.asarray(s, dtype=float)
        if s.shape != self.ab.shape or not all(map(math.isfinite, s.ravel().tolist())):
            return None
        try:  # four marks: the exact closed form (the least squares of N > 4 converges to it)
            G = homography_4_points(self.ab, s) if len(s) == 4 else estimate_homography(self.ab, s)
        except DegenerateGeometryError:
            return None
        M = self.K_hat_inv @ G
        # sqrt(|c_1| |c_2|): np.linalg.norm of a column is sqrt(x . x) of its contiguous copy (numpy's code,
        # without its per-call cost)
        c1, c2 = M[:, 0].copy(), M[:, 1].copy()
        lam = math.sqrt(math.sqrt(c1.dot(c1)) * math.sqrt(c2.dot(c2)))
        mu = self.ab_h @ G[2]
        Z = mu / lam if mu.sum() > 0 else -mu / lam  # G is known up to sign: the marks are in front
        if not (math.isfinite(lam) and lam > 0 and all(z > 0 for z in Z.tolist())):
            return None
        return Z


__all__ = ["DEPTH_STD_MAX", "PLANAR_TOL", "ModelPlaneDepths", "is_planar", "plane_coordinates"]
