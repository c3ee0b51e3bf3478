r"""The plane normal of 2.5D visual servoing estimated over time: one recursive estimate per decomposition branch.

The normal ``n*`` of the target plane is constant in the goal frame. One frame's four points determine the
motion *and* the normal exactly (8 equations, 8 unknowns of ``H = cRg + (ctg/d*) n*^T``, Eq. 7), up to the
decomposition's two-fold ambiguity; with pixel noise, the normal of one frame is as good as the perspective
of that view: on a small far target (weak perspective) it is undetermined to tens of degrees, and
the other branch of Eq. 7 is as close to the data. Here each admissible branch of the first frame is a
hypothesis ``i`` with a Gaussian estimate of ``n*``, its mean ``n_i`` and its information ``Lambda_i`` (2 x 2,
on the tangent plane at ``n_i``), and an accumulated cost ``C_i``. On every frame each hypothesis fits
``(cRg, ctg/d*, n*)`` to the points with its estimate as the prior (:func:`fit_plane_motion`, the one-step
recursive MAP estimate of a constant parameter, an iterated Kalman update),

.. math:: F_i = \min_{\mathbf{R}, \mathbf{t}, \boldsymbol\delta} \sum_j
          \frac{\lVert \pi((\mathbf{R} + \mathbf{t}\, \mathbf{n}(\boldsymbol\delta)^T) \mathbf{m}^*_j)
          - \mathbf{m}_j \rVert^2}{\sigma^2} + \boldsymbol\delta^T \boldsymbol\Lambda_i \boldsymbol\delta,

then takes the posterior (the fitted normal, the Schur complement of the pose block as ``Lambda_i``) and adds
``F_i``, its innovation's chi-square (2 degrees of freedom: 8 equations, 6 pose unknowns), to ``C_i``. The
information a frame adds is what it tells of the normal once the pose is fitted, zero at the goal (``t = 0``),
so the estimate keeps what the motion measured. ``C_i - C_k`` is twice the log-likelihood ratio of the
two branches (the wrong branch's normal moves with the camera: its prior and the data disagree more and
more): the hypothesis used is the one of lowest cost, switched only when another is lower by
:data:`SWITCH_CHI2` (a sequential test), the first one the branch closest to the prior normal. A
hypothesis :data:`PRUNE_CHI2` above the best is dropped.

``sigma`` is the measured points' noise in normalized coordinates (at least :data:`NOISE_FLOOR_PX`).
This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vsplan._types import Array
from vsplan.homography import PlanarMotion, motion_with_known_normal

#: Cost difference (chi-square units, ``2 ln`` of the likelihood ratio) at which the hypothesis used switches to a
#: better one: ``2 ln 100``, a sequential test whose error rates are about 1 %.
SWITCH_CHI2 = 2.0 * math.log(100.0)
#: Cost difference above the best hypothesis at which a hypothesis is dropped (``2 ln 1e6``).
PRUNE_CHI2 = 2.0 * math.log(1e6)
#: Smallest pixel noise (px) the costs are scaled with: exact projections still carry rounding and, with a wrong
#: ``K_hat``, a model error; 0.01 px is the order of the rendered camera's centroid noise at rest (docs/DESIGN.md).
NOISE_FLOOR_PX = 0.01
#: Largest rotation (rad) and normal (tangent units) step of one Levenberg-Marquardt iteration.
MAX_STEP = 0.2


def tangent_basis(n: Array) -> Array:
    """An orthonormal basis (3, 2) of the plane orthogonal to the unit vector ``n`` (3,), a smooth function of ``n``
    away from ``+-x``."""
    a = np.cross(n, (1.0, 0.0, 0.0) if abs(n[0]) < 0.9 else (0.0, 1.0, 0.0))
    a /= np.linalg.norm(a)
    return np.column_stack((a, np.cross(n, a)))


def _rodrigues(w: Array) -> Array:
    """``exp([w]x)`` (3, 3) of a rotation vector ``w`` (3,) rad."""
    th = math.sqrt(float(w @ w))
    W = np.array(((0.0, -w[2], w[1]), (w[2], 0.0, -w[0]), (-w[1], w[0], 0.0)))
    if th < 1e-8:
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + (math.sin(th) / th) * W + ((1.0 - math.cos(th)) / (th * th)) * W @ W


def residuals_and_jacobian(R: Array, t: Array, n: Array, Bn: Array, m_star_h: Array, m: Array) -> tuple[Array, Array]:
    r"""The transfer residuals of ``H = R + t n^T`` (Eq. 7) and their Jacobian.

    .. math:: \mathbf{r}_j = \pi(\mathbf{R}\mathbf{m}^*_j + (\mathbf{n}^T\mathbf{m}^*_j)\,\mathbf{t}) - \mathbf{m}_j

    Parameters
    ----------
    R : ndarray, shape (3, 3)
        ``cRg``.
    t : ndarray, shape (3,)
        ``ctg / d*``.
    n : ndarray, shape (3,)
        Unit normal (goal frame).
    Bn : ndarray, shape (3, 2)
        ``dn / d delta`` of the normal's two parameters ``delta``.
    m_star_h : ndarray, shape (N, 3)
        Homogeneous normalized desired points.
    m : ndarray, shape (N, 2)
        Normalized current points.

    Returns
    -------
    r : ndarray, shape (2N,)
        ``(u_0 - m_0x, v_0 - m_0y, ...)``.
    J : ndarray, shape (2N, 8)
        Columns ``dw`` (3, ``R <- exp([dw]x) R``), ``dt`` (3), ``d delta`` (2).
    """
    q = m_star_h @ R.T
    nd = m_star_h @ n
    p = q + nd[:, None] * t
    iz = 1.0 / p[:, 2]
    u, v = p[:, 0] * iz, p[:, 1] * iz
    N = m.shape[0]
    r = np.empty(2 * N)
    r[0::2], r[1::2] = u - m[:, 0], v - m[:, 1]
    dp = np.zeros((N, 3, 8))
    dp[:, 0, 1], dp[:, 0, 2] = q[:, 2], -q[:, 1]  # -[q]x
    dp[:, 1, 0], dp[:, 1, 2] = -q[:, 2], q[:, 0]
    dp[:, 2, 0], dp[:, 2, 1] = q[:, 1], -q[:, 0]
    dp[:, 0, 3] = dp[:, 1, 4] = dp[:, 2, 5] = nd
    dp[:, :, 6:] = t[None, :, None] * (m_star_h @ Bn)[:, None, :]
    J = np.empty((2 * N, 8))
    J[0::2] = iz[:, None] * (dp[:, 0] - u[:, None] * dp[:, 2])
    J[1::2] = iz[:, None] * (dp[:, 1] - v[:, None] * dp[:, 2])
    return r, J


@dataclass(frozen=True)
class PlaneFit:
    """One hypothesis' fit of a frame (:func:`fit_plane_motion`).

    Attributes
    ----------
    motion : PlanarMotion
        ``cRg`` (3, 3), ``ctg / d*`` (3,), the fitted normal ``n*`` (3,).
    info : ndarray, shape (2, 2)
        Posterior information of the normal on :func:`tangent_basis` of ``motion.n_star``, in ``1 / (normalized
        coordinate)^2`` scaled by ``1 / sigma^2`` (dimensionless).
    cost : float
        ``F`` (chi-square units): the residuals over ``sigma`` and the prior term.
    positive : bool
        Every point in front of both cameras under the fit.
    """

    motion: PlanarMotion
    info: Array
    cost: float
    positive: bool


def _cost(r: Array, delta: Array, prior_info: Array, inv_s2: float) -> float:
    return float(r @ r) * inv_s2 + float(delta @ prior_info @ delta)


def _normal(n0: Array, B0: Array, delta: Array) -> tuple[Array, Array]:
    """The normal ``(n0 + B0 delta) / |.|`` (3,) and its derivative ``dn / d delta`` (3, 2)."""
    raw = n0 + B0 @ delta
    rho = math.sqrt(float(raw @ raw))
    n = raw / rho
    return n, (B0 - np.outer(n, n @ B0)) / rho


def fit_plane_motion(
    start: PlanarMotion, prior_info: Array, m_star_h: Array, m: Array, sigma: float, iterations: int = 8
) -> PlaneFit:
    r"""The MAP fit of ``(cRg, ctg/d*, n*)`` to one frame with a Gaussian prior on the normal (Eq. 7).

    Minimizes :math:`F` of the module docstring by Levenberg-Marquardt, from ``start`` (its normal the prior's mean,
    ``n = (n_0 + B_0 \delta) / |.|``, :math:`\mathbf{B}_0` = :func:`tangent_basis` of ``n_0``), each step within
    :data:`MAX_STEP`. The posterior information of the normal is the Schur
    complement of the pose block of the normal equations,

    .. math:: \boldsymbol\Lambda^+ = \mathbf{A}_{nn} - \mathbf{A}_{np}\mathbf{A}_{pp}^{-1}\mathbf{A}_{pn},
              \qquad \mathbf{A} = \mathbf{J}^T\mathbf{J} / \sigma^2 + \mathrm{diag}(\mathbf{0}_6,
              \boldsymbol\Lambda),

    moved to the tangent basis at the fitted normal.

    Parameters
    ----------
    start : PlanarMotion
        Start of ``cRg``, ``ctg/d*``; ``start.n_star`` the prior's mean (unit).
    prior_info : ndarray, shape (2, 2)
        The prior's information on :func:`tangent_basis` of ``start.n_star`` (zero: no prior).
    m_star_h : ndarray, shape (N, 3)
        Homogeneous normalized desired points, ``N >= 4``.
    m : ndarray, shape (N, 2)
        Normalized current points.
    sigma : float
        Noise of a coordinate (normalized units, > 0).
    iterations : int
        Largest number of Levenberg-Marquardt steps (tried, accepted or not).

    Returns
    -------
    PlaneFit
    """
    n0 = start.n_star
    B0 = tangent_basis(n0)
    inv_s2 = 1.0 / (sigma * sigma)
    R, t, delta = start.cRg, start.ctg_over_d, np.zeros(2)
    n, Bn = n0, B0
    r, J = residuals_and_jacobian(R, t, n, Bn, m_star_h, m)
    cost = _cost(r, delta, prior_info, inv_s2)
    mu = 1e-4
    for _ in range(iterations):
        A = inv_s2 * (J.T @ J)
        A[6:, 6:] += prior_info
        g = inv_s2 * (J.T @ r)
        g[6:] += prior_info @ delta
        D = np.diag(np.diag(A)) + 1e-12 * np.trace(A) * np.eye(8)
        step = np.linalg.solve(A + mu * D, -g)
        big = max(math.sqrt(float(step[:3] @ step[:3])), math.sqrt(float(step[6:] @ step[6:])))
        if big > MAX_STEP:
            step *= MAX_STEP / big
        R1, t1, d1 = _rodrigues(step[:3]) @ R, t + step[3:6], delta + step[6:]
        n1, Bn1 = _normal(n0, B0, d1)
        r1, J1 = residuals_and_jacobian(R1, t1, n1, Bn1, m_star_h, m)
        c1 = _cost(r1, d1, prior_info, inv_s2)
        if not c1 <= cost:
            mu *= 10.0
            continue
        mu = max(mu * 0.1, 1e-9)
        done = cost - c1 <= 1e-12 * (1.0 + cost)
        R, t, delta, n, Bn, r, J, cost = R1, t1, d1, n1, Bn1, r1, J1, c1
        if done:
            break
    return _posterior(R, t, n, Bn, J, prior_info, inv_s2, cost, m_star_h)


def _posterior(
    R: Array, t: Array, n: Array, Bn: Array, J: Array, prior_info: Array, inv_s2: float, cost: float, m_star_h: Array
) -> PlaneFit:
    """The :class:`PlaneFit` at the solution: the normal's information (Schur complement) on the tangent basis
    at ``n``, and whether every point lies in front of both cameras."""
    A = inv_s2 * (J.T @ J)
    A[6:, 6:] += prior_info
    App, Apn = A[:6, :6], A[:6, 6:]
    try:
        S = A[6:, 6:] - Apn.T @ np.linalg.solve(App, Apn)
    except np.linalg.LinAlgError:
        S = A[6:, 6:].copy()
    M = tangent_basis(n).T @ Bn  # d(tangent coordinates at n) / d delta
    try:
        Mi = np.linalg.inv(M)
        info = Mi.T @ S @ Mi
    except np.linalg.LinAlgError:
        info = np.zeros((2, 2))
    info = 0.5 * (info + info.T)
    nd = m_star_h @ n
    zc = (m_star_h @ R.T)[:, 2] + nd * t[2]  # Z_j / Z*_j up to the positive factor n^T m*_j
    positive = bool(np.all(nd > 0) and np.all(zc > 0))
    return PlaneFit(PlanarMotion(R, t, n), info, cost, positive)


#: Frame cost (chi-square, 2 dof) above which a hypothesis' fit from its previous motion is also tried from the
#: frame's own homography with the normal held (:func:`vsplan.homography.motion_with_known_normal`): 2 ln 1000.
RESTART_CHI2 = 2.0 * math.log(1000.0)


@dataclass
class Hypothesis:
    """One branch: its last fit (mean normal ``fit.motion.n_star``, information ``fit.info``) and accumulated cost."""

    fit: PlaneFit
    cost: float = 0.0


def _better(a: PlaneFit, b: PlaneFit | None) -> bool:
    """Whether fit ``a`` is preferred to ``b``: in front of the cameras first, then the lower cost."""
    return b is None or (a.positive, -a.cost) > (b.positive, -b.cost)


class NormalHypotheses:
    """The recursive estimate of the plane normal per decomposition branch (see the module docstring).

    Parameters
    ----------
    candidates : list of PlanarMotion
        The first frame's admissible decompositions of ``H`` (every point in front of both cameras), >= 1.
    m_star_h : ndarray, shape (N, 3)
        Homogeneous normalized desired points.
    m : ndarray, shape (N, 2)
        The first frame's normalized points.
    sigma : float
        Noise of a coordinate, normalized units (> 0).
    n_prior : ndarray, shape (3,)
        Unit prior normal: the first hypothesis used is the branch closest to it.

    Attributes
    ----------
    hypotheses : list of Hypothesis
    active : int
        Index of the hypothesis used.
    """

    def __init__(self, candidates: list[PlanarMotion], m_star_h: Array, m: Array, sigma: float, n_prior: Array) -> None:
        self.m_star_h = m_star_h
        self.sigma = float(sigma)
        zero = np.zeros((2, 2))
        self.hypotheses = [Hypothesis(fit_plane_motion(c, zero, m_star_h, m, self.sigma)) for c in candidates]
        self.active = max(range(len(candidates)), key=lambda i: float(candidates[i].n_star @ n_prior))
        self.last = self.hypotheses[self.active].fit

    @property
    def n_hat(self) -> Array:
        """The used hypothesis' normal estimate (3,), unit, goal frame."""
        return self.hypotheses[self.active].fit.motion.n_star

    def update(self, m: Array, H: Array) -> PlaneFit:
        """One frame: every hypothesis fitted and updated, the used one chosen; this frame's fit of the used one.

        Parameters
        ----------
        m : ndarray, shape (N, 2)
            Normalized current points.
        H : ndarray, shape (3, 3)
            The frame's normalized Euclidean homography (a restart of a fit, see :data:`RESTART_CHI2`).
        """
        fits = []
        for h in self.hypotheses:
            mo = h.fit.motion
            fit = fit_plane_motion(mo, h.fit.info, self.m_star_h, m, self.sigma)
            if fit.cost > RESTART_CHI2 or not fit.positive:
                start = motion_with_known_normal(H, mo.n_star)
                alt = fit_plane_motion(start, h.fit.info, self.m_star_h, m, self.sigma)
                fit = alt if _better(alt, fit) else fit
            h.cost += fit.cost
            if fit.positive:
                h.fit = fit
            fits.append(fit)
        self.last = fits[self.active]
        self._select()
        return self.last

    def _select(self) -> None:
        """Switch to the lowest-cost hypothesis when :data:`SWITCH_CHI2` lower; drop those :data:`PRUNE_CHI2` above
        it."""
        hs = self.hypotheses
        best = min(range(len(hs)), key=lambda i: hs[i].cost)
        if hs[self.active].cost - hs[best].cost > SWITCH_CHI2:
            self.active = best
        keep = [h for i, h in enumerate(hs) if i == self.active or h.cost - hs[best].cost <= PRUNE_CHI2]
        if len(keep) < len(hs):
            active = hs[self.active]
            self.hypotheses = keep
            self.active = keep.index(active)
