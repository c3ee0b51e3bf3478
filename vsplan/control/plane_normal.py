r"""The two-fold ambiguity of the planar decomposition, resolved online by the tracking's own motion.

The planar planner (sec. 3) decomposes the homography between the initial and the desired image, Eq. (7).
Two of its decompositions put every point in front of both cameras, and two views cannot tell them apart:
both reproduce both images exactly. The planner takes the one whose normal ``n*`` is closest to a prior
(:func:`vsplan.homography.choose_decomposition`); with the wrong one the intermediate images ``H_k m*`` of
Eq. (11) are images of a plane that is not the target, which no camera pose reproduces.

**The shape of the image.** The normal of the target plane is fixed in the goal frame, and Eq. (7) says that
the homography of *every* view restricted to the plane's directions is a rotation:

.. math:: \mathbf{H}_\pi \mathbf{a} = {}^c\mathbf{R}_g \mathbf{a} \quad \forall\, \mathbf{a} \perp \mathbf{n}^*
          \qquad (7)

so with ``a, b`` an orthonormal basis of ``n*^T x = 0`` the 3x2 matrix ``B = H [a b]`` has equal singular
values (up to the scale of ``H``). The *normal residual* of a hypothesis ``n``,

.. math:: \kappa(\mathbf{H}, \mathbf{n}) = \sigma_1(\mathbf{H}[\mathbf{a}\ \mathbf{b}])
          / \sigma_2(\mathbf{H}[\mathbf{a}\ \mathbf{b}]) - 1 \ \ge 0,

vanishes for the true normal in every view, and for the other candidate only in the initial view.
:class:`PlaneNormalCheck` computes ``kappa`` of every candidate on the current image's homography (Eq. 5-6
with ``K_hat``) at each frame while the question is open, sums them over the frames (``S_plan``,
``S_other``: the sum averages the pixel noise of the 4-point homography, the same for both normals, while a
wrong normal's ``kappa`` grows with the motion), and

* **switches** when, after at least ``min_frames`` frames, ``S_plan > kappa_min`` and
  ``S_plan > ratio * S_other``: it replans from the current image with the other normal as the decomposition
  prior and continues on the new plan from that frame (checked again, at most ``max_switches`` times);
* **confirms** the plan when ``S_other > kappa_min`` and ``S_other > ratio * S_plan``: checking stops;
* leaves the question **undecided** (keeps the plan) once ``horizon`` of the reference's duration has passed:
  with a wrong ``K_hat`` ``H`` is ``A~^-1 A H A^-1 A~`` (Eq. 12), which fits no normal exactly.

**The image motion.** ``kappa`` measures a second-order effect, which pixel noise hides for a long time; the
depths do not: the two candidates give the marks different depths in the initial camera, and the image motion
under the applied twist depends on them to first order (Eq. 4). The check also carries each candidate's plane
along the applied twists and sums the squared residual between the measured displacement rate of the marks and
the one each plane predicts (:meth:`PlaneNormalCheck._flow_evidence`); it switches when the plan's sum exceeds
:data:`FLOW_RATIO` times the other's by at least :data:`FLOW_MIN_PX` per mark. The shape test keeps the first
word (tested first; its confirmation closes the question, since with a wrong ``K_hat`` the flow fits neither
plane exactly); the flow test only rejects. Measured rates: docs/DESIGN.md, hazards.

**Under pixel noise** (``noise_px >= LIKELIHOOD_MIN_PX``, the taught image's measured noise) both tests above
fail: the 4-point homography's ``kappa`` is 0.05-1 per frame for *both* normals, and the flow residual is
noise. There a
sequential Bayes factor decides instead (:class:`PlaneEvidence`): each hypothesis' marks, lifted from the
plan's averaged views, are carried along the applied twists; the images measured along the tracking are scored
against each hypothesis' projection with the noise ``sigma`` and the views' own error marginalized. The check
switches when the log Bayes factor of another plane against the plan's exceeds :data:`LLR_MIN` (after
``min_frames``), confirms when the plan's beats every other by as much, and keeps the evidence across a switch
(the views are the same; only which hypothesis the plan follows changes).

Cost while the question is open: one 4-point homography, a 2x2 eigenvalue problem and a few (N, M + 1)
products per candidate per frame. This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.camera import interaction_matrix, pixel_to_normalized
from vsplan.control.base import Controller, controller_twist
from vsplan.control.depth_observer import plane_transition
from vsplan.errors import InvalidInputError
from vsplan.geometry import integrate_twist, inv_pose
from vsplan.homography import (
    candidate_depths,
    decompose_homography,
    estimate_homography,
    euclidean_homography,
    homography_4_points,
)
from vsplan.planning.result import PlanResult

#: Sum of ``kappa`` over the frames so far below which the views do not discriminate (a camera still near the
#: initial view): measured per frame on the broad scenes 1e-4 - 1e-2 in the first frames (projection mode).
KAPPA_MIN = 0.005
#: How many times larger the rejected normal's summed ``kappa`` must be than the retained one's. Measured on
#: rendered 320x240 runs (pixel noise from blob detection, ``kappa`` ~0.1 per frame for both candidates):
#: right plans 0.3-1.6, wrong plans 3-9 after 20-30 frames.
KAPPA_RATIO = 2.5
#: Frames of the current plan before a switch may be decided (a single noisy frame never switches).
MIN_FRAMES = 3
#: Fraction of the reference's duration after which an open question is closed ("undecided"): the first
#: part of the path is where a wrong normal shows (the wrong plans lost a mark after a median of 15 frames).
HORIZON = 0.5
#: Plans a run may switch to.
MAX_SWITCHES = 2
#: Log-likelihood ratio of the two planes' predicted images (:meth:`PlaneNormalCheck._position_evidence`) past
#: which the measured noise decides: ``e^20`` to 1 (a Gaussian test at ~6 standard deviations).
LLR_MIN = 20.0
#: The smallest pixel noise (px) the likelihood test assumes: below it the model's own error (the drive's
#: response to a twist, the averaged initial image the points are lifted from) is not pixel noise.
SIGMA_FLOOR_PX = 0.05
#: The measured noise (px) from which the likelihood test decides. Below it the noise at rest does not describe
#: the features' error in motion: the rendered camera's centroids scatter 0.004-0.007 px at rest, but their
#: rasterization error while moving is ~0.03-0.1 px and the arms' drives saturate (``broad_targets_rendered``
#: trial 20 was lost with the likelihood test at that noise); there the shape and image-motion tests decide.
LIKELIHOOD_MIN_PX = 0.01
#: How many times larger the rejected plane's summed image-motion residual must be than the retained one's
#: (:meth:`PlaneNormalCheck._flow_evidence`). Measured: 0.0 on the right plans and 10^3 on the wrong one of the
#: first 12 scenes of ``configs/sweeps/broad_targets.toml`` after 3 frames (projection mode); on
#: ``broad_targets_rendered`` trial 7 (320x240, 0.1 px blob noise) the wrong plan's ratio is 1.0-1.4 over
#: frames 1-5, 2.5 at frame 7, 4.6 at frame 8 and 9.9 at frame 9.
FLOW_RATIO = 3.0
#: ... and the smallest difference of the two sums that counts, per mark, as an image displacement (px) over one
#: period: below it the motion so far (a nearly pure rotation, a camera at rest) does not tell the planes apart.
FLOW_MIN_PX = 0.5


def plane_basis(n: ArrayLike) -> Array:
    """An orthonormal basis ``[a b]`` (3, 2) of the plane ``n^T x = 0`` (``n`` (3,), any norm > 0)."""
    n = np.asarray(n, dtype=float)
    n = n / np.linalg.norm(n)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return np.column_stack((a, np.cross(n, a)))


def normal_residual(H: ArrayLike, n: ArrayLike) -> float:
    r"""``kappa(H, n) = sigma_1 / sigma_2 - 1`` of ``H [a b]`` (module docstring); 0 iff ``n`` fits Eq. (7).

    Parameters
    ----------
    H : array_like, shape (3, 3)
        A Euclidean homography (Eq. 6), any scale and sign.
    n : array_like, shape (3,)
        A plane normal hypothesis in the goal frame.

    Returns
    -------
    float
        ``>= 0``, unitless (``inf`` if ``H`` is singular on the plane).
    """
    return float(_kappas(np.asarray(H, dtype=float), plane_basis(n)[None])[0])


def _kappas(H: Array, bases: Array) -> Array:
    """``kappa`` of ``H`` (3, 3) for every basis of ``bases`` (M, 3, 2), shape (M,)."""
    B = np.einsum("ij,mjk->mik", H, bases)
    g00 = (B[:, :, 0] ** 2).sum(axis=1)
    g11 = (B[:, :, 1] ** 2).sum(axis=1)
    g01 = (B[:, :, 0] * B[:, :, 1]).sum(axis=1)
    half_tr = 0.5 * (g00 + g11)
    disc = np.sqrt(np.maximum(half_tr**2 - (g00 * g11 - g01**2), 0.0))
    lo, hi = half_tr - disc, half_tr + disc  # the eigenvalues of the 2x2 Gram matrix: sigma^2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(lo > 0.0, np.sqrt(hi / np.where(lo > 0.0, lo, 1.0)) - 1.0, np.inf)


def normal_candidates(s_init: ArrayLike, s_goal: ArrayLike, K_hat: ArrayLike) -> Array:
    """Plane normals (M, 3) of the decompositions of the initial-desired homography with every point in front.

    The visibility rule of :func:`vsplan.homography.choose_decomposition` (positive depths in both cameras);
    in general two candidates remain. Empty (0, 3) when the homography is a rotation (no observable normal).
    """
    return candidate_planes(s_init, s_goal, K_hat)[0]


def candidate_planes(s_init: ArrayLike, s_goal: ArrayLike, K_hat: ArrayLike) -> tuple[Array, Array]:
    """:func:`normal_candidates` with each candidate's depths over ``d*`` at the initial image.

    Returns
    -------
    normals : ndarray, shape (M, 3)
        As :func:`normal_candidates`.
    depths : ndarray, shape (M, N)
        ``Z_j / d*`` of the marks in the initial camera under each candidate
        (:func:`vsplan.homography.candidate_depths`, Eq. 8).
    """
    K_hat = np.asarray(K_hat, dtype=float)
    s_goal = np.asarray(s_goal, dtype=float)
    m_star = pixel_to_normalized(s_goal, K_hat)
    H = euclidean_homography(estimate_homography(s_goal, s_init), K_hat, m_star)
    normals, depths = [], []
    for c in decompose_homography(H):
        zg, zc = candidate_depths(c, m_star)
        if np.all(zg > 0) and np.all(zc > 0):
            normals.append(c.n_star)
            depths.append(zc)
    n_marks = len(np.asarray(s_init))
    return np.array(normals, dtype=float).reshape(-1, 3), np.array(depths, dtype=float).reshape(len(normals), n_marks)


def plane_hypotheses(plan: PlanResult) -> tuple[Array, Array]:
    """The planar plan's alternative normals and every hypothesis' depths at its first image.

    One decomposition (:func:`candidate_planes`) of the plan's first and last images with the planner's ``K``.

    Returns
    -------
    others : ndarray, shape (M, 3)
        The candidate normals other than the one closest to ``plan.n_star`` (empty for a known-target plan or
        without an alternative).
    depths : ndarray, shape (M + 1, N)
        ``Z_j / d*`` of the marks at ``plan.features[0]``: the plan's own candidate first, then ``others``'
        (empty without an alternative).
    """
    n_marks = len(plan.features[0])
    if plan.n_star is None:
        return np.zeros((0, 3)), np.zeros((0, n_marks))
    normals, depths = candidate_planes(plan.features[0], plan.features[-1], plan.K)
    if len(normals) == 0:
        return normals, depths
    own = int(np.argmax(normals @ np.asarray(plan.n_star, dtype=float)))
    order = [own] + [i for i in range(len(normals)) if i != own]
    return np.delete(normals, own, axis=0), depths[order]


def other_normals(plan: PlanResult) -> Array:
    """The candidate normals (M, 3) of a planar plan's first and last images other than its own ``n*``.

    :func:`normal_candidates` of ``plan.features[0]`` and ``plan.features[-1]`` with the planner's ``K``,
    without the one closest to ``plan.n_star``; empty for a known-target plan or without an alternative
    (:func:`plane_hypotheses`).
    """
    return plane_hypotheses(plan)[0]


def _lifted_marks(s_init: Array, s_goal: Array, K_hat: Array, d_star: float, ref: Array | None) -> tuple[Array, Array]:
    """Each candidate plane's marks (M, N, 3, m) in the initial camera and its normal (M, 3): the depths of
    :func:`candidate_planes` times ``d*`` along the rays of ``s_init``; ordered as the normals ``ref`` (M, 3)
    if given (the closest), else as found."""
    normals, depths = candidate_planes(s_init, s_goal, K_hat)
    if ref is not None:
        if len(normals) != len(ref):
            raise InvalidInputError("a perturbed view changed the number of candidate planes")
        order = [int(np.argmax(normals @ n)) for n in ref]
        normals, depths = normals[order], depths[order]
    K_inv = np.linalg.inv(K_hat)
    xb = np.column_stack((s_init, np.ones(len(s_init)))) @ K_inv.T
    xb /= xb[:, 2:3]
    return d_star * depths[:, :, None] * xb[None], normals


class PlaneEvidence:
    r"""The evidence of the images measured along the tracking for each plane hypothesis of a planar plan.

    Each hypothesis ``h`` (a candidate of :func:`candidate_planes`: the plan's own first) puts the marks at
    ``X_h(theta)`` in the initial camera, a function of the plan's two views ``theta = (s_init, s*)`` (4N px),
    measured with the noise of their means (``sigma^2 / n`` per coordinate: ``C``). The camera moves by the
    exact SE(3) step of each applied twist (:func:`vsplan.geometry.integrate_twist`); frame ``k`` predicts
    ``p_{h,k}(theta)`` (Eq. 1, ``K_hat``) with residual ``r = s_k - p_{h,k}(theta-hat)`` and Jacobian ``J_{h,k}``
    (finite differences of ``X_h``, the projection's analytically). Linearized, the stacked residuals of ``h``
    are Gaussian with covariance ``sigma^2 I + J C J^T`` (the pixel noise, and the views' error shared by every
    frame), so the negative log-likelihood, with ``A = sum J^T J``, ``b = sum J^T r``, ``c = sum r^T r``, is
    (up to terms common to all hypotheses, Woodbury's identity)

    .. math::

        \mathcal{L}_h = \tfrac12 \big[ (c - \mathbf{b}^T (\sigma^2 \mathbf{C}^{-1} + \mathbf{A})^{-1}
        \mathbf{b}) / \sigma^2 + \log\det(\mathbf{I} + \mathbf{C} \mathbf{A} / \sigma^2) \big] ,

    and ``L_plan - L_h`` is the log Bayes factor of ``h`` against the plan's plane. Marginalizing the views'
    error is what makes it fair: a right plane from noisy views does not predict the motion exactly either, and
    the exact-parameter ratio rejected right plans (a 6 deg normal error on a 66 deg tilt, 0.11 px of noise).

    Parameters
    ----------
    plan : PlanResult
        The planar plan (``features[0]``, ``features[-1]``, ``d_star``, ``n_star``).
    K_hat : ndarray, shape (3, 3)
        Estimated intrinsics (px).
    sigma_px : float
        Pixel noise of one frame (px, per coordinate), > 0.
    view_frames : (int, int)
        Frames averaged into the initial and the desired image.
    """

    #: Finite-difference step of the views' Jacobian (px): far below the noise, far above rounding.
    STEP_PX = 1e-3

    def __init__(self, plan: PlanResult, K_hat: Array, sigma_px: float, view_frames: tuple[int, int]) -> None:
        s0 = np.asarray(plan.features[0], dtype=float)
        sg = np.asarray(plan.features[-1], dtype=float)
        d_star = float(plan.d_star) if plan.d_star is not None else 1.0
        X, normals = _lifted_marks(s0, sg, K_hat, d_star, None)
        own = int(np.argmax(normals @ np.asarray(plan.n_star, dtype=float)))
        order = [own] + [i for i in range(len(normals)) if i != own]
        self.normals, self._X = normals[order], X[order]
        theta = np.concatenate((s0.ravel(), sg.ravel()))
        n = s0.size
        J = np.empty((*self._X.shape, theta.size))  # (M, N, 3, 4N)
        for q in range(theta.size):
            cols = []
            for sign in (1.0, -1.0):
                t = theta.copy()
                t[q] += sign * self.STEP_PX
                cols.append(_lifted_marks(t[:n].reshape(s0.shape), t[n:].reshape(sg.shape), K_hat, d_star,
                                          self.normals)[0])  # fmt: skip
            J[..., q] = (cols[0] - cols[1]) / (2 * self.STEP_PX)
        self._dX = J
        self.K_hat = K_hat
        self.sigma2 = float(sigma_px) ** 2
        self._var = np.concatenate((np.full(n, self.sigma2 / view_frames[0]), np.full(n, self.sigma2 / view_frames[1])))
        m = len(self.normals)
        self._A = np.zeros((m, theta.size, theta.size))
        self._b = np.zeros((m, theta.size))
        self._c = np.zeros(m)
        self._rMc = np.eye(4)  # the current camera's pose in the initial camera
        self.frames = 0

    def move(self, T: Array, dt: float) -> None:
        """The camera moved for ``dt`` (s) at the twist ``T`` (6,) (m/s, rad/s, camera frame)."""
        self._rMc = integrate_twist(self._rMc, T, dt)

    def add(self, s: Array) -> None:
        """Add the image ``s`` (N, 2) px measured at the current pose (nothing if a mark is behind a camera)."""
        cMr = inv_pose(self._rMc)
        R = cMr[:3, :3]
        P = self._X @ R.T + cMr[:3, 3]  # (M, N, 3)
        Z = P[..., 2]
        if not np.all(Z > 0):
            return
        x, y = P[..., 0] / Z, P[..., 1] / Z
        Kp = self.K_hat[:2, :2]
        pred = np.stack((x, y), axis=-1) @ Kp.T + self.K_hat[:2, 2]
        r = (s[None] - pred).reshape(len(P), -1)  # (M, 2N)
        dproj = np.zeros((*P.shape[:2], 2, 3))  # d(x, y)/dP, (M, N, 2, 3)
        dproj[..., 0, 0] = dproj[..., 1, 1] = 1.0 / Z
        dproj[..., 0, 2], dproj[..., 1, 2] = -x / Z, -y / Z
        G = np.einsum("ab,mnbc,cd->mnad", Kp, dproj, R)  # d pred / d X, (M, N, 2, 3)
        Jk = np.einsum("mnad,mndq->mnaq", G, self._dX).reshape(len(P), r.shape[1], -1)  # (M, 2N, 4N)
        self._A += np.einsum("mkp,mkq->mpq", Jk, Jk)
        self._b += np.einsum("mkp,mk->mp", Jk, r)
        self._c += (r * r).sum(axis=1)
        self.frames += 1

    def predicted(self, h: int) -> Array:
        """Hypothesis ``h``'s image (N, 2) px at the current pose: its marks from the averaged views, moved."""
        cMr = inv_pose(self._rMc)
        P = self._X[h] @ cMr[:3, :3].T + cMr[:3, 3]
        return (P[:, :2] / P[:, 2:3]) @ self.K_hat[:2, :2].T + self.K_hat[:2, 2]

    def neg_log_likelihoods(self) -> Array:
        """``L_h`` (M,) of every hypothesis (class docstring), unitless."""
        out = np.empty(len(self._c))
        for h in range(len(out)):
            M = np.diag(self.sigma2 / self._var) + self._A[h]
            quad = (self._c[h] - self._b[h] @ np.linalg.solve(M, self._b[h])) / self.sigma2
            logdet = np.linalg.slogdet(np.eye(len(self._var)) + self._var[:, None] * self._A[h] / self.sigma2)[1]
            out[h] = 0.5 * (quad + logdet)
        return out

    def log_ratios(self, h: int) -> Array:
        """The log Bayes factor (M,) of every hypothesis against hypothesis ``h`` (> 0: it explains the images
        better)."""
        L = self.neg_log_likelihoods()
        return L[h] - L


class PlaneNormalCheck:
    """Tracking of a planar plan, replanned if the motion shows its plane normal is the wrong one.

    See the module docstring for the test. The twist is always the wrapped controller's, unchanged; a switch
    is an ``info["event"]`` (``cause``, the summed ``kappa`` of both normals, the new plan's status, steps and
    duration), collected in ``ServoResult.events``. The new plan is checked the same way (its own candidates,
    sums restarted), at most :data:`MAX_SWITCHES` times in a run.

    Parameters
    ----------
    plan : PlanResult
        The initial planar plan (``n_star`` set).
    build : callable
        ``PlanResult -> Controller`` with the same gains and time law, with ``dt``, ``duration_s``.
    replan : callable
        ``(s (N, 2) px, n_prior (3,)) -> PlanResult``: a planar plan from the current image with that prior.
    K_hat : array_like, shape (3, 3)
        Estimated intrinsics (px).
    kappa_min, ratio : float
        :data:`KAPPA_MIN`, :data:`KAPPA_RATIO`.
    min_frames : int
        :data:`MIN_FRAMES`.
    horizon : float
        :data:`HORIZON`.
    max_switches : int
        :data:`MAX_SWITCHES`.
    first : Controller, optional
        The controller of ``plan`` (default ``build(plan)``).
    flow_ratio, flow_min_px : float
        :data:`FLOW_RATIO`, :data:`FLOW_MIN_PX`.
    noise_px : float
        The features' measured pixel noise (px, per coordinate; ``ControllerInputs.noise_px``): from
        :data:`LIKELIHOOD_MIN_PX` on, the planes' Bayes factor decides (:class:`PlaneEvidence`, with
        ``max(noise_px, SIGMA_FLOOR_PX)``).
    llr_min : float
        :data:`LLR_MIN`.
    view_frames : (int, int)
        Frames averaged into the plan's initial and desired images (``servo.initial_frames``,
        ``servo.teach_frames``).
    """

    #: Partial occlusion is handled by the wrapped tracker (no check while a mark is missing).
    accepts_partial = True

    def __init__(
        self,
        plan: PlanResult,
        build: Callable[[PlanResult], Controller],
        replan: Callable[[Array, Array], PlanResult],
        K_hat: ArrayLike,
        kappa_min: float = KAPPA_MIN,
        ratio: float = KAPPA_RATIO,
        min_frames: int = MIN_FRAMES,
        horizon: float = HORIZON,
        max_switches: int = MAX_SWITCHES,
        first: Controller | None = None,
        flow_ratio: float = FLOW_RATIO,
        flow_min_px: float = FLOW_MIN_PX,
        noise_px: float = 0.0,
        llr_min: float = LLR_MIN,
        view_frames: tuple[int, int] = (1, 1),
    ) -> None:
        if plan.n_star is None:
            raise InvalidInputError("PlaneNormalCheck needs a planar plan (n_star set)")
        if not (noise_px >= 0 and llr_min > 0):
            raise InvalidInputError(f"need noise_px >= 0 and llr_min > 0; got {noise_px}, {llr_min}")
        if not (flow_ratio > 1 and flow_min_px > 0):
            raise InvalidInputError(f"need flow_ratio > 1 and flow_min_px > 0; got {flow_ratio}, {flow_min_px}")
        if not (kappa_min > 0 and ratio > 1 and min_frames >= 1 and 0 < horizon <= 1 and max_switches >= 0):
            raise InvalidInputError(f"need kappa_min > 0, ratio > 1, min_frames >= 1, 0 < horizon <= 1, "
                                    f"max_switches >= 0; got {kappa_min}, {ratio}, {min_frames}, {horizon}, "
                                    f"{max_switches}")  # fmt: skip
        self.plan0 = plan
        self.build = build
        self.replan = replan
        self.K_hat = np.asarray(K_hat, dtype=float)
        self._K_inv = np.linalg.inv(self.K_hat)
        self.kappa_min, self.ratio = float(kappa_min), float(ratio)
        self.min_frames, self.horizon, self.max_switches = int(min_frames), float(horizon), int(max_switches)
        self.first = build(plan) if first is None else first
        self.dt = float(self.first.dt)  # type: ignore[attr-defined]
        self.flow_ratio = float(flow_ratio)
        n_marks = len(plan.features[0])
        #: :data:`FLOW_MIN_PX` as a summed squared rate in normalized units (1/s^2), for every mark.
        self._flow_floor = n_marks * (float(flow_min_px) / (float(self.K_hat[0, 0]) * self.dt)) ** 2
        self._hypotheses0: tuple[Array, Array] | None = None  # plane_hypotheses(plan), once for every reset
        #: The likelihood test's noise (px), None without noise (the shape and image-motion tests decide).
        self.sigma_px = max(float(noise_px), SIGMA_FLOOR_PX) if noise_px >= LIKELIHOOD_MIN_PX else None
        self.llr_min = float(llr_min)
        self.view_frames = (int(view_frames[0]), int(view_frames[1]))
        self.reset()

    def reset(self) -> None:
        """Back to the initial plan, the question open."""
        self.ctl = self.first
        self.ctl.reset()
        self._start(self.plan0, 0)
        self.switches = 0
        #: The planes' evidence under noise (:class:`PlaneEvidence`, from the initial plan's views, kept across
        #: switches), None without noise or alternative; ``hypothesis`` its index of the current plan's plane.
        self.likelihood: PlaneEvidence | None = None
        self.hypothesis = 0
        if self.sigma_px is not None and len(self.candidates):
            self.likelihood = PlaneEvidence(self.plan0, self.K_hat, self.sigma_px, self.view_frames)
        self._last_stamp: int | None = None

    def _start(self, plan: PlanResult, k0: int) -> None:
        if plan is self.plan0:  # a function of the plan alone: computed once (the constructor and the run reset)
            if self._hypotheses0 is None:
                self._hypotheses0 = plane_hypotheses(plan)
            candidates, depths = self._hypotheses0
        else:
            candidates, depths = plane_hypotheses(plan)
        self.plan = plan
        self.k0 = k0
        self.plan_normal = np.asarray(plan.n_star, dtype=float)
        self.candidates = candidates
        self.s_goal = np.asarray(plan.features[-1], dtype=float)
        self._m_star = (self._K_inv[:2, :2] @ self.s_goal.T).T + self._K_inv[:2, 2]
        self._bases = np.stack([plane_basis(n) for n in (self.plan_normal, *candidates)])
        self.sum_plan = 0.0
        self.sum_other = np.zeros(len(candidates))
        self._planes = self._initial_planes(plan, depths)
        self.flow_plan = 0.0
        self.flow_other = np.zeros(len(candidates))
        self._x_prev: Array | None = None
        self._T_prev: Array | None = None
        #: ``None`` while open, then "confirmed", "undecided", "replan_failed" (or no candidate: "unambiguous").
        self.decision: str | None = None if len(candidates) else "unambiguous"

    def _initial_planes(self, plan: PlanResult, depths: Array) -> Array:
        """``w = n / d`` (M + 1, 3) of each hypothesis' plane (``depths`` (M + 1, N), over ``d*``:
        :func:`plane_hypotheses`) in the camera of the plan's first image (``1 / Z_j = x-bar_j^T w``, ``x``
        normalized with ``K_hat``), the scale from the plan's ``d*``; (0, 3) without an alternative."""
        if len(depths) < 2:
            return np.zeros((0, 3))
        d_star = float(plan.d_star) if plan.d_star is not None else 1.0
        x0 = self._normalized(np.asarray(plan.features[0], dtype=float))
        xb = np.column_stack((x0, np.ones(len(x0))))
        return np.linalg.lstsq(xb, (1.0 / (d_star * depths)).T, rcond=None)[0].T

    def _likelihood_twist(self, s: Array, k: int, m: int | None, fresh: bool) -> tuple[Array, dict[str, Any]]:
        """:meth:`twist` under noise: the planes' Bayes factor (:class:`PlaneEvidence`) switches or confirms."""
        kk = k - self.k0
        ev = self.likelihood
        assert ev is not None
        if self._T_prev is not None:
            ev.move(self._T_prev, self.dt)
        if fresh:
            ev.add(np.asarray(s, dtype=float))
        if kk * self.dt > self.horizon * float(self.ctl.duration_s):  # type: ignore[attr-defined]
            self.decision = "undecided"
            return controller_twist(self.ctl, s, kk, m)
        llr = ev.log_ratios(self.hypothesis)  # > 0: that plane explains the images better than the plan's
        llr[self.hypothesis] = -np.inf
        i = int(np.argmax(llr))
        if kk >= self.min_frames and self.switches < self.max_switches and llr[i] > self.llr_min:
            cause = f"log Bayes factor {llr[i]:.1f} > {self.llr_min:g} against the plan's plane"
            before = self.switches
            # the new plan starts from that plane's image of the current pose: the averaged views moved by the
            # applied twists, less noisy than the one frame measured now
            out = self._switch(s, k, ev.normals[i], cause, {"llr": float(llr[i])}, start=ev.predicted(i))
            if self.switches > before:  # switched: the evidence continues, on that plane
                self.hypothesis = i
            return out
        if np.all(llr < -self.llr_min):
            self.decision = "confirmed"
        return self._remember(controller_twist(self.ctl, s, kk, m))

    def _normalized(self, s: Array) -> Array:
        return (self._K_inv[:2, :2] @ s.T).T + self._K_inv[:2, 2]

    def _flow_evidence(self, s: Array) -> None:
        r"""Add this frame's image-motion residual of every plane hypothesis, then remember ``s`` (N, 2) px.

        Each hypothesis' plane ``w_h`` (:meth:`_initial_planes`) is moved with the twist ``T = (v, omega)``
        returned at the previous frame (the plane is fixed in the world; :mod:`vsplan.control.depth_observer`),
        and the measured displacement rate of the marks is compared with the one Eq. (4) predicts at the
        mid-points ``x_m`` with that plane's depths:

        .. math::

           \dot{\mathbf{w}}_h = -\boldsymbol{\omega} \times \mathbf{w}_h + \mathbf{w}_h (\mathbf{w}_h^T \mathbf{v}),
           \qquad
           r_h = \sum_j \Big\| \frac{\mathbf{x}_{k,j} - \mathbf{x}_{k-1,j}}{\Delta t}
                 - \mathbf{L}(\mathbf{x}_{m,j}, 1 / \bar{\mathbf{x}}_{m,j}^T \mathbf{w}_h)\, \mathbf{T} \Big\|^2 .

        ``flow_plan`` and ``flow_other`` accumulate ``r_h`` (normalized units, 1/s^2) over the frames where the
        best hypothesis explains the motion to :data:`FLOW_MIN_PX` per mark: where none does, the twist was not
        the one applied (a saturated or lagging drive, a push), and the frame is no evidence (on
        ``broad_targets_rendered`` trial 20 the unstable first plan's saturated frames 6-9 favoured the wrong
        plane 5.5 : 1).
        """
        x = self._normalized(s)
        if self._x_prev is not None and self._T_prev is not None and len(self._planes):
            T = self._T_prev
            v, om = T[:3], T[3:]
            W = self._planes = plane_transition(self._planes, T, self.dt)
            xm = 0.5 * (x + self._x_prev)
            flow = (x - self._x_prev) / self.dt
            inv_Z = np.column_stack((xm, np.ones(len(xm)))) @ W.T  # (N, M + 1)
            L = interaction_matrix(xm, np.ones(len(xm))).reshape(-1, 2, 6)  # Eq. (4) at Z = 1
            # the measured rate minus each plane's prediction L_w omega + (L_v v) / Z_h, (N, 2, M + 1)
            res = (flow - L[:, :, 3:] @ om)[:, :, None] - (L[:, :, :3] @ v)[:, :, None] * inv_Z[:, None, :]
            rx, ry = res[:, 0], res[:, 1]
            r = (rx * rx + ry * ry).sum(axis=0)  # (M + 1,)
            if r.min() <= self._flow_floor:  # else no plane explains this motion: not the twist applied
                self.flow_plan += float(r[0])
                self.flow_other += r[1:]
        self._x_prev = x

    @property
    def duration_s(self) -> float:
        """When the current reference ends (s from the start of the run)."""
        return self.k0 * self.dt + float(self.ctl.duration_s)  # type: ignore[attr-defined]

    def reference_ended(self, k: int) -> bool:
        """Whether the current reference has ended at frame ``k``."""
        return self.ctl.reference_ended(k - self.k0)

    def kappas(self, s: Array) -> tuple[float, Array]:
        """``kappa`` of the plan's normal and of every other candidate on the image ``s`` (N, 2) px.

        ``H`` from the normalized points (Eq. 5-6 with ``K_hat``): exactly through four points
        (:func:`vsplan.homography.homography_4_points`), least squares for more.
        """
        m = (self._K_inv[:2, :2] @ np.asarray(s, dtype=float).T).T + self._K_inv[:2, 2]
        if len(m) == 4:
            H = homography_4_points(self._m_star, m)
        else:
            H = estimate_homography(self._m_star, m)
        k = _kappas(H, self._bases)
        return float(k[0]), k[1:]

    #: A time-stamped measurement is passed on to the tracker; a stale one (its frame already seen) adds no
    #: evidence.
    accepts_stamps = True

    def twist(self, s: Array, k: int, measured_at: int | None = None) -> tuple[Array, dict[str, Any]]:
        """The current plan's twist at frame ``k``, after replanning if the check rejects its normal.

        ``measured_at``: the frame ``s`` was measured at (:func:`vsplan.control.base.controller_twist`)."""
        kk = k - self.k0
        m = None if measured_at is None else measured_at - self.k0
        stale = measured_at is not None and measured_at == self._last_stamp
        self._last_stamp = measured_at
        if self.decision is not None:
            return controller_twist(self.ctl, s, kk, m)
        if self.likelihood is not None:
            return self._likelihood_twist(s, k, m, not stale and bool(np.all(np.isfinite(s))))
        if stale or not np.all(np.isfinite(s)):
            self._x_prev = None
            return controller_twist(self.ctl, s, kk, m)
        if kk == 0:
            self._flow_evidence(np.asarray(s, dtype=float))
            return self._remember(controller_twist(self.ctl, s, kk, m))
        if kk * self.dt > self.horizon * float(self.ctl.duration_s):  # type: ignore[attr-defined]
            self.decision = "undecided"
            return controller_twist(self.ctl, s, kk, m)
        try:
            kp, ko = self.kappas(s)
        except (InvalidInputError, ValueError, np.linalg.LinAlgError):  # degenerate view: no evidence
            self._x_prev = None
            return controller_twist(self.ctl, s, kk, m)
        self.sum_plan += kp
        self.sum_other += ko
        self._flow_evidence(np.asarray(s, dtype=float))
        j = int(np.argmin(self.sum_other))
        sp, so = self.sum_plan, float(self.sum_other[j])
        may_switch = kk >= self.min_frames and self.switches < self.max_switches
        if may_switch and sp > self.kappa_min and sp > self.ratio * so:
            cause = f"summed kappa {sp:.4f} of the plan's normal > {self.ratio:g} x {so:.4f}"
            return self._switch(s, k, self.candidates[j], cause, self._evidence(j))
        if so > self.kappa_min and so > self.ratio * sp:  # the shape of the image confirms the plan's plane
            self.decision = "confirmed"
            return self._remember(controller_twist(self.ctl, s, kk, m))
        # the image motion, unless the image's shape already confirmed the plan (with a wrong K_hat the flow of
        # Eq. (4) fits neither plane exactly, and the shape test is the more reliable one where it discriminates)
        jf = int(np.argmin(self.flow_other))
        fp, fo = self.flow_plan, float(self.flow_other[jf])
        if may_switch and fp - fo > self._flow_floor and fp > self.flow_ratio * fo:
            cause = f"image-motion residual {fp:.3g} of the plan's plane > {self.flow_ratio:g} x {fo:.3g}"
            return self._switch(s, k, self.candidates[jf], cause, self._evidence(jf))
        return self._remember(controller_twist(self.ctl, s, kk, m))

    def _evidence(self, j: int) -> dict[str, float]:
        """The summed evidence for the plan's plane and for candidate ``j``'s (the switch event's fields)."""
        return {"kappa_plan": self.sum_plan, "kappa_other": float(self.sum_other[j]),
                "flow_plan": self.flow_plan, "flow_other": float(self.flow_other[j])}  # fmt: skip

    def _remember(self, out: tuple[Array, dict[str, Any]]) -> tuple[Array, dict[str, Any]]:
        T = out[0]
        self._T_prev = np.array(T, dtype=float) if np.all(np.isfinite(T)) else None
        return out

    def _switch(
        self, s: Array, k: int, n_new: Array, cause: str, evidence: dict[str, float], start: Array | None = None
    ) -> tuple[Array, dict[str, Any]]:
        c0 = time.perf_counter()
        event: dict[str, Any] = {"t": k * self.dt, "frame": k, "cause": f"plane normal rejected: {cause}",
                                 **evidence, "n_star": n_new.tolist()}  # fmt: skip
        try:
            plan = self.replan(np.array(s if start is None else start, dtype=float), n_new)
        except (InvalidInputError, ValueError) as exc:
            self.decision = "replan_failed"
            event.update(plan_status="error", plan_steps=0, message=str(exc))
            T, info = self.ctl.twist(s, k - self.k0)
            return T, {**info, "event": event}
        event.update(plan_status=str(plan.status), plan_steps=int(plan.steps), plan_time_s=time.perf_counter() - c0)
        if not plan.converged:
            self.decision = "replan_failed"
            event["message"] = plan.message
            T, info = self.ctl.twist(s, k - self.k0)
            return T, {**info, "event": event}
        self.switches += 1
        self.ctl = self.build(plan)
        self.ctl.reset()
        self._start(plan, k)
        event["duration_s"] = float(self.ctl.duration_s)  # type: ignore[attr-defined]
        self._flow_evidence(np.asarray(s, dtype=float))  # the new plan starts at this image
        T, info = self._remember(self.ctl.twist(s, 0))
        return T, {**info, "event": event}


__all__ = [
    "HORIZON",
    "KAPPA_MIN",
    "KAPPA_RATIO",
    "LIKELIHOOD_MIN_PX",
    "LLR_MIN",
    "MAX_SWITCHES",
    "MIN_FRAMES",
    "PlaneEvidence",
    "PlaneNormalCheck",
    "normal_candidates",
    "normal_residual",
    "other_normals",
]
