"""Two-view geometry of a plane: homography estimation, Eq. (5)-(8), decomposition and the choice rule.

Conventions: the reference view is the *desired* (goal) camera ``g``; the current view is ``c``.
``mu_j p_j = G p*_j`` (Eq. 5) maps desired pixels to current pixels; ``H = A^-1 G A`` (Eq. 6) and::

    H = cRg + (ctg / d*) n*^T                       (Eq. 7)

with the plane ``n*^T X = d*`` in the goal frame (``n*`` unit, pointing from the camera towards the
plane, ``d* > 0``). This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.camera import pixel_to_normalized
from vsplan.errors import CameraBehindPlaneError, DegenerateGeometryError, InvalidInputError, PointBehindCameraError
from vsplan.geometry import seq_matmul

_I3 = np.eye(3)


@dataclass(frozen=True)
class PlanarMotion:
    """One decomposition of ``H`` (Eq. 7).

    Attributes
    ----------
    cRg : ndarray, shape (3, 3)
    ctg_over_d : ndarray, shape (3,)
        ``ctg / d*`` (unitless).
    n_star : ndarray, shape (3,)
        Unit plane normal in the goal frame.
    """

    cRg: Array
    ctg_over_d: Array
    n_star: Array

    @property
    def gRc(self) -> Array:
        """Rotation of the current camera in the goal frame, shape (3, 3)."""
        return self.cRg.T

    @property
    def gtc_over_d(self) -> Array:
        """``t_{d*} = gtc / d*`` = ``-gRc (ctg / d*)``, shape (3,)."""
        return -self.cRg.T @ self.ctg_over_d


def check_not_collinear(p: Array, name: str, tol: float = 1e-6) -> None:
    """Raise :class:`DegenerateGeometryError` if the 2D points (N, 2) are (nearly) collinear.

    The test is on the smallest singular value of the centred points relative to the largest (scale-free).
    """
    q = p - p.mean(axis=0)
    sv = np.linalg.svd(q, compute_uv=False)
    if sv[0] == 0 or sv[-1] / sv[0] < tol:
        raise DegenerateGeometryError(f"{name}: the points are collinear (singular values {sv.tolist()})")


def estimate_homography(p_star: ArrayLike, p: ArrayLike) -> Array:
    r"""Projective homography ``G`` with ``mu_j p_j = G p*_j`` (Eq. 5), from N >= 4 correspondences.

    .. math:: \mu_j \mathbf{p}_j = \mathbf{G}_\pi \mathbf{p}_j^* \qquad (5)

    Least squares (``cv2.findHomography`` with method 0) on all points; ``G`` is normalized to
    ``G[2, 2] = 1``.

    Parameters
    ----------
    p_star : array_like, shape (N, 2)
        Desired-image pixels.
    p : array_like, shape (N, 2)
        Current-image pixels.

    Returns
    -------
    ndarray, shape (3, 3)
    """
    p_star = np.asarray(p_star, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    G, _ = cv2.findHomography(p_star, p, 0)
    if G is None or not np.all(np.isfinite(G)):
        raise DegenerateGeometryError("cv2.findHomography found no homography between the two images")
    return _refine_homography(G / G[2, 2], p_star, p)


def _refine_homography(G: Array, p_star: Array, p: Array, iterations: int = 5) -> Array:
    """Gauss-Newton polish of ``G`` (``G[2,2] = 1``) on the transfer error, in float64.

    ``cv2.findHomography`` returns ``G`` to about 1e-6 relative accuracy; the decomposition of Eq. (7) and the
    planned trajectories need it to machine precision on exact data.
    """
    g = G.reshape(-1)[:8].copy()
    ph = np.column_stack((p_star, np.ones(len(p_star))))
    for _ in range(iterations):
        Gm = np.append(g, 1.0).reshape(3, 3)
        q = ph @ Gm.T
        w = q[:, 2]
        r = (q[:, :2] / w[:, None] - p).reshape(-1)
        J = np.zeros((2 * len(p), 8))
        J[0::2, 0:3] = ph / w[:, None]
        J[1::2, 3:6] = ph / w[:, None]
        J[0::2, 6:8] = -(q[:, 0] / w**2)[:, None] * p_star
        J[1::2, 6:8] = -(q[:, 1] / w**2)[:, None] * p_star
        step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        g += step
        if np.abs(step).max() < 1e-15 * max(1.0, np.abs(g).max()):
            break
    return np.append(g, 1.0).reshape(3, 3)


def euclidean_homography(G: ArrayLike, K: ArrayLike, m_star: ArrayLike | None = None) -> Array:
    r"""Euclidean homography ``H = A^-1 G A`` (Eq. 6), scaled so that it equals ``R + t n^T`` exactly.

    .. math:: \mathbf{H}_\pi = \mathbf{A}^{-1} \mathbf{G}_\pi \mathbf{A} \qquad (6)

    The scale is fixed by the middle singular value (``sigma_2(R + t n^T) = 1``) and the sign by positive
    depth ratios: ``H m*_j = (Z_j / Z*_j) m_j`` must have a positive third component for the points
    ``m_star`` (normalized desired coordinates, shape (N, 2)) when given.
    """
    K = np.asarray(K, dtype=float)
    H = np.linalg.solve(K, np.asarray(G, dtype=float) @ K)
    H = H / np.linalg.svd(H, compute_uv=False)[1]
    if m_star is not None:
        m = np.column_stack((np.asarray(m_star, dtype=float), np.ones(len(m_star))))
        if np.median((H @ m.T)[2]) < 0:
            H = -H
    return H


def decompose_homography(H: ArrayLike) -> list[PlanarMotion]:
    r"""All decompositions of a Euclidean homography (``cv2.decomposeHomographyMat``, up to 4), Eq. (7).

    .. math:: \mathbf{H}_\pi = {}^c\mathbf{R}_g + \frac{{}^c\mathbf{t}_g}{d^*} \mathbf{n}^{*T} \qquad (7)

    When ``H`` is (numerically) a rotation -- the camera at the goal position, ``t/d* -> 0`` -- OpenCV returns
    a single candidate with a zero normal: the normal is unobservable. Such candidates are dropped, so the
    list is empty then; :func:`motion_with_known_normal` handles that case.
    """
    n, Rs, ts, ns = cv2.decomposeHomographyMat(np.asarray(H, dtype=np.float64), np.eye(3))
    out = []
    for i in range(n):
        nn = ns[i].reshape(3)
        norm = float(np.linalg.norm(nn))
        if not np.isfinite(norm) or norm < 1e-9:
            continue
        out.append(PlanarMotion(Rs[i], ts[i].reshape(3), nn / norm))
    return out


def _projective_basis(p: list[list[float]]) -> tuple[tuple[float, float, float], ...] | None:
    """``A`` (3x3, nested tuples) with ``A e_i ~ p_i`` (i = 1, 2, 3) and ``A (1, 1, 1)^T ~ p_4`` for four points
    ``(x, y, 1)``: the columns ``lambda_i p_i`` with ``lambda = adj([p_1 p_2 p_3]) p_4``. ``None`` if three of the
    points are collinear (``det [p_1 p_2 p_3] = 0`` or some ``lambda_i = 0``)."""
    (x1, y1), (x2, y2), (x3, y3), (x4, y4) = p
    c11, c12, c13 = y2 - y3, x3 - x2, x2 * y3 - x3 * y2
    c21, c22, c23 = y3 - y1, x1 - x3, x3 * y1 - x1 * y3
    c31, c32, c33 = y1 - y2, x2 - x1, x1 * y2 - x2 * y1
    l1 = c11 * x4 + c12 * y4 + c13
    l2 = c21 * x4 + c22 * y4 + c23
    l3 = c31 * x4 + c32 * y4 + c33
    if (c13 + c23 + c33) * l1 * l2 * l3 == 0.0:
        return None
    return (l1 * x1, l2 * x2, l3 * x3), (l1 * y1, l2 * y2, l3 * y3), (l1, l2, l3)


def homography_4_points(m_star: Array, m: Array) -> Array:
    r"""The homography ``H`` with ``mu_j m_j = H m*_j`` (Eq. 5) through exactly four correspondences, up to scale.

    .. math:: \mu_j \mathbf{m}_j = \mathbf{H} \mathbf{m}_j^*, \qquad
              \mathbf{H} \propto \mathbf{B}\, \mathrm{adj}(\mathbf{A}) \qquad (5)

    Four points in general position are a projective basis: ``A`` maps the canonical basis ``e_1, e_2, e_3,
    (1, 1, 1)`` to the desired points, ``B`` to the current ones (columns ``lambda_i p_i``,
    ``lambda = adj([p_1 p_2 p_3]) p_4``), so ``H = B A^-1`` (Hartley & Zisserman 2003, sec. 2.3 and
    exercise 4.9(i)). Written out on floats (~1/50 of :func:`estimate_homography`'s least squares and
    Gauss-Newton polish, which converge to this same exact solution for four points: the transfer error is
    zero up to rounding, ~1e-13 in normalized coordinates); the 2.5D controller uses it on every frame.
    :func:`normalize_euclidean` then fixes the scale and the sign.

    Parameters
    ----------
    m_star, m : ndarray, shape (4, 2)
        Desired and current points (normalized coordinates or pixels).

    Returns
    -------
    ndarray, shape (3, 3)
        ``H`` up to a (non-zero) scale.

    Raises
    ------
    InvalidInputError
        Not four correspondences.
    DegenerateGeometryError
        Three of the points (of either image) are collinear, or a coordinate is not finite.
    """
    ps, pc = np.asarray(m_star, dtype=float).tolist(), np.asarray(m, dtype=float).tolist()
    if len(ps) != 4 or len(pc) != 4:
        raise InvalidInputError(f"homography_4_points needs exactly 4 correspondences, got {len(ps)} and {len(pc)}")
    A, B = _projective_basis(ps), _projective_basis(pc)
    if A is None or B is None:
        raise DegenerateGeometryError("the four points do not determine a homography (three are collinear)")
    (a, b, c), (d, e, f), (g, h, i) = A
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = B
    a00, a01, a02 = e * i - f * h, c * h - b * i, b * f - c * e  # adj(A)
    a10, a11, a12 = f * g - d * i, a * i - c * g, c * d - a * f
    a20, a21, a22 = d * h - e * g, b * g - a * h, a * e - b * d
    H = np.array((
        (b00 * a00 + b01 * a10 + b02 * a20, b00 * a01 + b01 * a11 + b02 * a21, b00 * a02 + b01 * a12 + b02 * a22),
        (b10 * a00 + b11 * a10 + b12 * a20, b10 * a01 + b11 * a11 + b12 * a21, b10 * a02 + b11 * a12 + b12 * a22),
        (b20 * a00 + b21 * a10 + b22 * a20, b20 * a01 + b21 * a11 + b22 * a21, b20 * a02 + b21 * a12 + b22 * a22),
    ))  # fmt: skip
    if not np.all(np.isfinite(H)):
        raise DegenerateGeometryError("the four points do not determine a homography (non-finite coordinates)")
    return H


def normalize_euclidean(H: Array, m_star_h: Array) -> Array:
    """``H`` scaled by ``1 / sigma_2(H)`` and signed so that the depth ratios ``(H m*_j)_3`` are positive.

    The normalization of :func:`euclidean_homography` (``sigma_2(R + t n^T) = 1``, Eq. 7) for an ``H`` already
    in normalized coordinates; ``m_star_h`` (N, 3) are the homogeneous desired points.
    """
    H = H / np.linalg.svd(H, compute_uv=False)[1]
    h0, h1, h2 = H[2].tolist()
    z = sorted(h0 * x + h1 * y + h2 * w for x, y, w in m_star_h.tolist())
    k = len(z) // 2
    if (z[k] if len(z) % 2 else z[k - 1] + z[k]) < 0:  # the sign of the median of the depth ratios
        H = -H
    return H


def choose_motion(H: Array, m_star_h: Array, n_prior: Array) -> PlanarMotion | None:
    """:func:`decompose_homography` then :func:`choose_decomposition`, on arrays (the per-frame path of 2.5D VS).

    The same rule: candidates with a (near) zero normal are dropped; of those that put every point in front of
    both cameras (``n*^T m*_j > 0`` and the third component of ``cRg m*_j / (n*^T m*_j) + ctg / d*`` positive,
    as in :func:`candidate_depths`), the one whose normal is closest to ``n_prior`` (the first on a tie).
    Evaluated on floats (up to 4 candidates x N points) instead of several small-array calls per candidate.

    Parameters
    ----------
    H : ndarray, shape (3, 3)
        Normalized Euclidean homography (Eq. 7).
    m_star_h : ndarray, shape (N, 3)
        Homogeneous normalized desired points.
    n_prior : ndarray, shape (3,)
        Unit prior normal.

    Returns
    -------
    PlanarMotion or None
        ``None`` when no candidate has a defined normal (``H`` is a rotation: :func:`motion_with_known_normal`).

    Raises
    ------
    PointBehindCameraError
        If no candidate puts every point in front of both cameras.
    """
    n, Rs, ts, ns = cv2.decomposeHomographyMat(np.asarray(H, dtype=np.float64), _I3)
    pts = m_star_h.tolist()
    p0, p1, p2 = np.asarray(n_prior, dtype=float).reshape(3).tolist()
    best, best_dot = -1, -math.inf
    normals = []
    for i in range(n):
        a, b, c = ns[i].reshape(3).tolist()
        norm = math.sqrt(a * a + b * b + c * c)
        normals.append((a / norm, b / norm, c / norm) if math.isfinite(norm) and norm >= 1e-9 else None)
    if all(nn is None for nn in normals):
        return None
    for i, nn in enumerate(normals):
        if nn is None:
            continue
        a, b, c = nn
        r20, r21, r22 = Rs[i][2].tolist()
        t2 = float(ts[i][2, 0])
        for x, y, w in pts:
            nd = a * x + b * y + c * w
            if not (nd > 0 and (r20 * x + r21 * y + r22 * w) / nd + t2 > 0):
                break
        else:  # every point in front of both cameras
            d = a * p0 + b * p1 + c * p2
            if d > best_dot:
                best, best_dot = i, d
    if best < 0:
        raise PointBehindCameraError("no decomposition of the homography puts every point in front of both cameras")
    return PlanarMotion(Rs[best], ts[best].reshape(3), np.array(normals[best]))


def motion_with_known_normal(H: ArrayLike, n: ArrayLike) -> PlanarMotion:
    """``(cRg, ctg/d*)`` from ``H = R + t n^T`` (Eq. 7) when the plane normal ``n`` is known.

    For ``a``, ``b`` orthonormal with ``a x b = n``: ``R a = H a``, ``R b = H b`` (since ``n^T a = 0``) and
    ``R n = (H a) x (H b)``; the result is projected onto SO(3) (polar decomposition) and
    ``t = (H - R) n``. Exact for an exact ``H`` and ``n``; used when the decomposition is degenerate
    (``t -> 0``: ``H`` is a rotation and the normal is unobservable).
    """
    H = np.asarray(H, dtype=float)
    n = np.asarray(n, dtype=float)
    n = n / np.linalg.norm(n)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    Ha, Hb = H @ a, H @ b
    R = np.column_stack((Ha, Hb, np.cross(Ha, Hb))) @ np.vstack((a, b, n))
    U, _, Vt = np.linalg.svd(R)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return PlanarMotion(R, (H - R) @ n, n.copy())


def candidate_depths(motion: PlanarMotion, m_star: Array) -> tuple[Array, Array]:
    """Depths over ``d*`` of the points in the goal and the current camera, each shape (N,).

    Goal: ``Z*_j / d* = 1 / (n*^T m*_j)``. Current: third component of
    ``cRg (m*_j / (n*^T m*_j)) + ctg / d*`` (equal to ``rho_j`` of Eq. 8).
    """
    m = np.column_stack((m_star, np.ones(len(m_star))))
    ndot = m @ motion.n_star
    with np.errstate(divide="ignore"):
        Xg = m / ndot[:, None]
    Xc = Xg @ motion.cRg.T + motion.ctg_over_d
    return 1.0 / ndot, Xc[:, 2]


def choose_decomposition(
    candidates: list[PlanarMotion], m_star: Array, n_prior: ArrayLike = (0.0, 0.0, 1.0)
) -> PlanarMotion:
    """The documented choice rule among the decompositions of ``H``.

    1. *Visibility*: keep the candidates for which every reference point has a positive depth in both the
       goal and the current camera (:func:`candidate_depths`). This leaves two candidates in general.
    2. *Prior normal*: among those, take the one whose plane normal ``n*`` is closest (largest dot product)
       to ``n_prior`` -- by default the goal camera's optical axis, i.e. the desired view looks at the plane
       from the front, as in a positioning task.

    Raises
    ------
    PointBehindCameraError
        If no candidate puts every point in front of both cameras.
    """
    prior = np.asarray(n_prior, dtype=float)
    prior = prior / np.linalg.norm(prior)
    visible = []
    for c in candidates:
        zg, zc = candidate_depths(c, m_star)
        if np.all(zg > 0) and np.all(zc > 0):
            visible.append(c)
    if not visible:
        raise PointBehindCameraError("no decomposition of the homography puts every point in front of both cameras")
    return max(visible, key=lambda c: float(c.n_star @ prior))


def planar_motion_from_images(
    p_star: ArrayLike, p: ArrayLike, K: ArrayLike, n_prior: ArrayLike = (0.0, 0.0, 1.0)
) -> tuple[PlanarMotion, Array, Array]:
    """``(R, t/d*, n*)`` between the desired and current images of a planar target, Eq. (5)-(7).

    Raises
    ------
    CameraBehindPlaneError
        If ``det H <= 0``: the current camera is behind the plane (``cv2.decomposeHomographyMat`` would
        decompose ``-H``).

    Returns
    -------
    motion : PlanarMotion
        The chosen decomposition (:func:`choose_decomposition`).
    G : ndarray, shape (3, 3)
        Projective homography (Eq. 5).
    H : ndarray, shape (3, 3)
        Euclidean homography (Eq. 6), normalized.
    """
    K = np.asarray(K, dtype=float)
    p_star = np.asarray(p_star, dtype=float)
    m_star = pixel_to_normalized(p_star, K)
    G = estimate_homography(p_star, p)
    H = euclidean_homography(G, K, m_star)
    det = float(np.linalg.det(H))
    if not det > 0:
        raise CameraBehindPlaneError(
            f"initial camera behind the target plane (det H = {det:.3g} <= 0, H = A^-1 G A of Eq. 6 with the "
            "depth ratios made positive): the marks cannot be seen from there"
        )
    candidates = decompose_homography(H)
    if not candidates:  # pure rotation: the normal is unobservable, take the prior
        return motion_with_known_normal(H, n_prior), G, H
    return choose_decomposition(candidates, m_star, n_prior), G, H


def rho(motion_gRc: Array, t_d: Array, n_star: Array, m: Array) -> Array:
    r"""``rho_j = Z_j / d*``, Eq. (8), for the current normalized points ``m`` (N, 2); shape (N,).

    .. math:: \rho_j = \frac{Z_j}{d^*} = \frac{1 + \mathbf{n}^{*T} {}^c\mathbf{R}_g^T ({}^c\mathbf{t}_g / d^*)}
              {\mathbf{n}^{*T} {}^c\mathbf{R}_g^T \mathbf{A}^{-1} \mathbf{p}_j} \qquad (8)

    ``rho_j = (1 - n*^T t_{d*}) / (n*^T gRc m_j)`` -- Eq. (8) with ``cRg^T (ctg / d*) = -t_{d*}``.
    """
    mh = np.column_stack((m, np.ones(len(m))))
    return (1.0 - seq_matmul(n_star, t_d)) / seq_matmul(mh, seq_matmul(np.asarray(motion_gRc).T, n_star))


def homography_from_motion(gRc: ArrayLike, t_d: ArrayLike, n_star: ArrayLike) -> Array:
    r"""Euclidean homography of the plane from the motion, Eq. (7), shape (3, 3).

    .. math:: \mathbf{H}_\pi = {}^g\mathbf{R}_c^T - {}^g\mathbf{R}_c^T \mathbf{t}_{d^*} \mathbf{n}^{*T}
              \qquad (7)

    Parameters
    ----------
    gRc : array_like, shape (3, 3)
    t_d : array_like, shape (3,)
        ``t_{d*} = gtc / d*`` (unitless).
    n_star : array_like, shape (3,)
        Unit plane normal in the goal frame.
    """
    R = np.asarray(gRc, dtype=float)
    return R.T - np.outer(seq_matmul(R.T, t_d), np.asarray(n_star, dtype=float))


def transfer_points(H: ArrayLike, m_star: ArrayLike) -> Array:
    r"""Current normalized points from the desired ones through ``H``, Eq. (11) (and (13)), shape (N, 2).

    .. math:: \mu_j \mathbf{p}_{j,k} = \mathbf{G}_{\pi,k} \mathbf{p}^*_j = \mathbf{A} \mathbf{H}_{\pi,k}
              \mathbf{A}^{-1} \mathbf{p}^*_j \qquad (11)

    written in normalized coordinates ``m = A^-1 p``: ``mu_j m_j = H m*_j``, then divided by the last
    component. With an estimate ``A~`` of the intrinsics this is Eq. (13) (the planner's ``K`` is ``A~``).

    Parameters
    ----------
    H : array_like, shape (3, 3)
    m_star : array_like, shape (N, 2) or (N, 3)
        Desired normalized points (homogeneous if 3 columns).
    """
    m = np.asarray(m_star, dtype=float)
    if m.shape[1] == 2:
        m = np.column_stack((m, np.ones(len(m))))
    mh = seq_matmul(m, np.asarray(H, dtype=float).T)
    return np.column_stack((mh[:, 0] / mh[:, 2], mh[:, 1] / mh[:, 2]))


def miscalibrated_homography(H: ArrayLike, K_true: ArrayLike, K_hat: ArrayLike) -> Array:
    r"""Euclidean homography estimated with wrong intrinsics ``A~``, Eq. (12), shape (3, 3).

    .. math:: \hat{\mathbf{H}}_{\pi} = \tilde{\mathbf{A}}^{-1} \mathbf{A} \mathbf{H}_{\pi}
              \mathbf{A}^{-1} \tilde{\mathbf{A}} \qquad (12)

    Under hypothesis H1 this error propagates along the path, and Eq. (13) (:func:`transfer_points` with
    ``A~``) gives back the true images: ``A~ H^_k A~^-1 = A H_k A^-1`` (the planned trajectories do not depend
    on the intrinsics; ``tests/test_homography.py``).
    """
    Kt = np.asarray(K_true, dtype=float)
    Kh = np.asarray(K_hat, dtype=float)
    return np.linalg.solve(Kh, Kt @ np.asarray(H, dtype=float) @ np.linalg.solve(Kt, Kh))
