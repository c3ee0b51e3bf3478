"""Potential fields of the planner: the attractive parabola (Eq. 2) and the field-of-view barrier (Eq. 3).

The repulsive potential is written in principal-point-centred pixel coordinates ``(u - u0, v - v0)``,
so the image limits are ``u_m = -u0 < 0 < u_M = width - u0`` and ``v_m = -v0 < 0 < v_M = height - v0``.

Two rules make the barrier of Eq. (3) usable on any scene (issue 10; docs/DESIGN.md, measured hazards):

* **The goal is never inside the barrier.** Each point ``j`` and each image edge ``e`` (left, right, top,
  bottom) has its own influence distance ``alpha_je = min(alpha, goal_fraction * d*_je)``, where ``d*_je`` is
  the distance (px) of the *desired* point ``j`` to edge ``e`` (:func:`influence_distances`). The barrier
  acts only where some ``d_je < alpha_je``; at the desired image every ``d_je = d*_je > alpha_je`` (for
  ``goal_fraction < 1``), so ``V_r(s*) = 0`` and ``grad V_r(s*) = 0`` for *any* goal inside the image: the goal
  is the minimum of ``V = V_a + V_r``. (With one ``alpha`` for all, a desired point within ``alpha`` of an edge
  made the goal a point of the barrier and every plan stalled.) The barrier still tends to infinity at every
  edge, so no planned point leaves the image.
* **The barrier is smooth** (``barrier="smooth"``, the default). Eq. (3) switches on for *all* points when
  *one* enters its set ``C``, a jump of ``V_r`` and of its gradient at the edge of ``C``; the planned path
  zig-zags along that edge. The smooth variant keeps Eq. (3)'s log barrier (same ``1/(2 d)`` force close to an
  edge) but blends each point-edge term to zero at ``d = alpha_je`` with a zero first and second derivative
  (C2): :func:`smooth_barrier_term`. ``barrier="paper"`` is Eq. (3) as printed (with ``C`` defined by the
  per-point distances above).

A third rule makes the barrier hold for marks that are disks, not points (issue 10, ``broad_targets_rendered``):

* **The barrier's bounds keep a clearance of each mark's image extent.** A disk mark of radius ``R`` (m)
  at depth ``Z`` is a blob of radius ``c ~ f R / Z`` (px) around its centre; it touches the border (and
  the tracker loses it) when its *centre* comes within ``c`` of an edge. The limits of Eq. (3) are
  therefore the image edges moved inwards by ``c`` (:meth:`ImageLimits.from_intrinsics`,
  ``clearance``): ``u_m = -u0 + c``, ``u_M = width - u0 - c`` (and the same for ``v``), so every ``d_je``
  above is the distance of the disk's *rim* to the edge, and the goal rule reads
  ``alpha_je = min(alpha, goal_fraction (d*_je - c))`` (the desired disk, not only its centre, must be
  inside the image). Where ``c`` comes from is decided once, :func:`mark_clearance_px` (called by the path
  generators, :func:`vsplan.planning.core.border_clearance`): the largest ``f R / Z_j`` over the marks'
  depths at the initial and the desired pose as the plan estimates them. Point features (``R = 0``, the
  projection mode) have ``c = 0``: the barrier is then exactly the one above.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array

Barrier = Literal["smooth", "paper"]
#: Accepted values of the ``barrier`` planner option.
BARRIERS: tuple[str, ...] = ("smooth", "paper")


def attractive_potential(upsilon: ArrayLike, a: float = 1.0) -> float:
    """``V_a = 1/2 a ||Upsilon - Upsilon_g||^2`` with ``Upsilon_g = 0`` (sec. 2).

    .. math:: V_a = \\tfrac{1}{2} a \\|\\Upsilon\\|^2
    """
    u = np.asarray(upsilon, dtype=float)
    return 0.5 * a * float(u @ u)


def attractive_force(upsilon: ArrayLike, a: float = 1.0) -> Array:
    """Attractive force of Eq. (2), shape (6,) in Upsilon units.

    .. math:: \\mathbf{F}_a(\\Upsilon) = -\\nabla V_a = -a \\Upsilon \\qquad (2)
    """
    return -a * np.asarray(upsilon, dtype=float)


@dataclass(frozen=True)
class ImageLimits:
    """Image limits in principal-point-centred pixels and the barrier's influence distance.

    Attributes
    ----------
    u_m, u_M, v_m, v_M : float
        ``u_m = -u0``, ``u_M = width - u0``, ``v_m = -v0``, ``v_M = height - v0`` (px); ``u_m < 0 < u_M``.
    alpha : float
        Distance of influence of the image edges (px), Eq. (3) (before the per-point limit of
        :func:`influence_distances`).
    clearance : float
        How far inside the image edges the limits are (px): the marks' image radius (module docstring);
        ``u_m = -u0 + clearance`` etc. 0 for point features. :meth:`margin` is measured to these limits; a
        centre's distance to the image border is ``margin + clearance``.
    """

    u_m: float
    u_M: float
    v_m: float
    v_M: float
    alpha: float
    clearance: float = 0.0

    @classmethod
    def from_intrinsics(
        cls, K: ArrayLike, image_size: tuple[int, int], alpha: float, clearance: float = 0.0
    ) -> ImageLimits:
        """Limits of a ``width x height`` image whose principal point is ``(K[0,2], K[1,2])``, moved inwards by
        ``clearance`` (px) on every side.

        .. math:: u_m = -u_0 + c, \\quad u_M = w - u_0 - c, \\quad v_m = -v_0 + c, \\quad v_M = h - v_0 - c
                  \\qquad \\text{(the limits of Eq. 3)}

        Raises
        ------
        ValueError
            The principal point is outside the image, ``alpha <= 0``, or the clearance is negative or leaves
            the principal point outside the limits (Eq. (3)'s form needs ``u_m < 0 < u_M``).
        """
        K = np.asarray(K, dtype=float)
        w, h = image_size
        u0, v0 = float(K[0, 2]), float(K[1, 2])
        if not (0.0 < u0 < w and 0.0 < v0 < h):
            raise ValueError(f"principal point ({u0}, {v0}) must lie inside the {w}x{h} image")
        if not alpha > 0:
            raise ValueError(f"alpha must be > 0 px, got {alpha}")
        c = float(clearance)
        if not (0.0 <= c < min(u0, w - u0, v0, h - v0)):
            raise ValueError(f"clearance must be >= 0 px and leave the principal point inside the limits, got {c}")
        return cls(-u0 + c, w - u0 - c, -v0 + c, h - v0 - c, float(alpha), c)

    def edge_distances(self, uc: ArrayLike, vc: ArrayLike) -> Array:
        """Distances (px) of centred points to the left, right, top and bottom edges, (N,) -> (N, 4)."""
        uc = np.asarray(uc, dtype=float)
        vc = np.asarray(vc, dtype=float)
        return np.column_stack((uc - self.u_m, self.u_M - uc, vc - self.v_m, self.v_M - vc))

    def margin(self, uc: Array, vc: Array) -> Array:
        """Distance (px) of centred points to the nearest edge, shape (N,) -> (N,); negative outside."""
        return np.minimum(np.minimum(uc - self.u_m, self.u_M - uc), np.minimum(vc - self.v_m, self.v_M - vc))


def mark_clearance_px(K: ArrayLike, radius_m: float, depths_m: ArrayLike) -> float:
    """Clearance of the barrier (px): the largest image radius of a disk mark at the given depths.

    .. math:: c = \\max_j \\frac{f R}{Z_j}, \\qquad f = \\max(f_x, f_y)

    (the radius of the image of a fronto-parallel disk; a tilted disk is foreshortened across its tilt
    axis and not larger along it, to first order). The one place the barrier's clearance is decided
    (module docstring); ``radius_m = 0`` (point features) gives 0.

    Parameters
    ----------
    K : array_like, shape (3, 3)
        Intrinsics the plan works with (px).
    radius_m : float
        Disk radius of the marks (m), >= 0.
    depths_m : array_like, shape (M,)
        Depths of the marks (m) at the poses considered, all > 0.

    Raises
    ------
    ValueError
        ``radius_m < 0`` or a depth is not positive.
    """
    if not radius_m >= 0:
        raise ValueError(f"mark radius must be >= 0 m, got {radius_m}")
    if radius_m == 0:
        return 0.0
    Z = np.asarray(depths_m, dtype=float)
    if Z.size == 0 or not np.all(Z > 0):
        raise ValueError("the marks' depths must be > 0 m to size their image")
    K = np.asarray(K, dtype=float)
    return float(max(K[0, 0], K[1, 1]) * radius_m / Z.min())


def influence_distances(uc_goal: ArrayLike, vc_goal: ArrayLike, lim: ImageLimits, goal_fraction: float) -> Array:
    """Per point and edge influence distances ``alpha_je = min(alpha, goal_fraction * d*_je)`` (px), (N, 4).

    ``d*_je`` is the distance of the desired point ``j`` (centred pixels ``uc_goal, vc_goal``, shape (N,)) to
    edge ``e`` (order of :meth:`ImageLimits.edge_distances`) of ``lim``, i.e. to the image edge minus the
    clearance (the desired disk's rim, module docstring). With ``0 < goal_fraction < 1`` every desired point
    lies outside the influence band of every edge, so the barrier vanishes at the goal (module docstring).

    Raises
    ------
    ValueError
        If a desired point is not strictly inside the image.
    """
    d_star = lim.edge_distances(uc_goal, vc_goal)
    if np.any(d_star <= 0):
        raise ValueError("every desired point must lie strictly inside the image")
    return np.minimum(lim.alpha, goal_fraction * d_star)


def in_influence_region(uc: ArrayLike, vc: ArrayLike, lim: ImageLimits, alpha_je: ArrayLike | None = None) -> bool:
    """Whether ``s`` is in the set ``C`` of Eq. (3): some point within its influence distance of an edge.

    The printed definition (``u_j in [u_m alpha] cap [u_M - alpha u_M]``) is read as
    ``u_j in [u_m, u_m + alpha] cup [u_M - alpha, u_M]`` (and the same for ``v``), with ``alpha`` replaced by
    the per-point, per-edge ``alpha_je`` (:func:`influence_distances`; ``lim.alpha`` everywhere if ``None``).
    """
    d = lim.edge_distances(uc, vc)
    a = lim.alpha if alpha_je is None else np.asarray(alpha_je, dtype=float)
    return bool(np.any(d <= a))


def smooth_barrier_term(d: ArrayLike, alpha: ArrayLike) -> tuple[Array, Array]:
    """One point-edge term of the smooth barrier and its derivative in ``d``, elementwise.

    .. math::
        \\phi(d) = -\\ln x + (x - 1) - \\tfrac{1}{2}(x - 1)^2, \\quad x = d / \\alpha < 1; \\qquad
        \\phi(d) = 0, \\quad d \\ge \\alpha

    ``phi`` is Eq. (3)'s log barrier ``-ln d`` minus its first two Taylor terms at ``d = alpha``, so that
    ``phi = phi' = phi'' = 0`` there (C2), ``phi -> +inf`` as ``d -> 0``, and
    ``phi'(d) = -(1 - x)^2 / d < 0`` (monotone; ``~ -1/d`` at the edge, as Eq. (3)).

    Returns
    -------
    phi, dphi_dd : ndarray
        Value and derivative (1/px); ``+inf`` and ``-inf`` where ``d <= 0``.
    """
    d = np.asarray(d, dtype=float)
    alpha = np.broadcast_to(np.asarray(alpha, dtype=float), d.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = d / alpha
        inside = x < 1.0
        phi = np.where(inside, -np.log(x) + (x - 1.0) - 0.5 * (x - 1.0) ** 2, 0.0)
        dphi = np.where(inside, -((1.0 - x) ** 2) / d, 0.0)
    phi = np.where(d <= 0, np.inf, phi)
    dphi = np.where(d <= 0, -np.inf, dphi)
    return phi, dphi


def repulsive_potential(
    uc: ArrayLike, vc: ArrayLike, lim: ImageLimits, alpha_je: ArrayLike | None = None, barrier: Barrier = "smooth"
) -> float:
    """Field-of-view barrier ``V_r(s)``, Eq. (3) (``barrier="paper"``) or its C2 variant (``"smooth"``).

    .. math::
        V_r^{paper}(\\mathbf{s}) = \\tfrac{1}{2} \\log \\prod_{j=1}^n
        \\frac{1}{(1 - \\frac{u_j}{u_M})(1 - \\frac{u_j}{u_m})(1 - \\frac{v_j}{v_M})(1 - \\frac{v_j}{v_m})}
        \\ \\text{if}\\ \\mathbf{s} \\in C, \\ 0\\ \\text{else} \\qquad (3)

    .. math::
        V_r^{smooth}(\\mathbf{s}) = \\tfrac{1}{2} \\sum_{j=1}^n \\sum_{e=1}^4 \\phi_{\\alpha_{je}}(d_{je})

    with ``d_je`` the distance of point ``j`` to edge ``e`` and ``phi`` of :func:`smooth_barrier_term`. ``C``
    and the ``alpha_je`` are those of :func:`in_influence_region` / :func:`influence_distances`; both are
    ``+inf`` if a point is on or outside an edge.

    Parameters
    ----------
    uc, vc : array_like, shape (N,)
        Principal-point-centred pixel coordinates.
    lim : ImageLimits
    alpha_je : array_like, shape (N, 4), optional
        Influence distances (px); ``lim.alpha`` everywhere if ``None``.
    barrier : {"smooth", "paper"}
    """
    uc = np.asarray(uc, dtype=float)
    vc = np.asarray(vc, dtype=float)
    d = lim.edge_distances(uc, vc)
    a = np.broadcast_to(lim.alpha if alpha_je is None else np.asarray(alpha_je, dtype=float), d.shape)
    if np.min(d) <= 0:
        return float("inf")
    if barrier == "smooth":
        return 0.5 * float(np.sum(smooth_barrier_term(d, a)[0]))
    _check_barrier(barrier)
    if not np.any(d <= a):
        return 0.0
    f = (1 - uc / lim.u_M) * (1 - uc / lim.u_m) * (1 - vc / lim.v_M) * (1 - vc / lim.v_m)
    return -0.5 * float(np.sum(np.log(f)))


def repulsive_gradient_s(
    uc: ArrayLike, vc: ArrayLike, lim: ImageLimits, alpha_je: ArrayLike | None = None, barrier: Barrier = "smooth"
) -> Array:
    """``(dV_r/ds)^T`` of :func:`repulsive_potential`, shape (2N,) ordered ``(u_1, v_1, ..., u_N, v_N)``, 1/px.

    Paper (Eq. 3): ``dV_r/du_j = 1/2 (1/(u_M - u_j) + 1/(u_m - u_j))`` (and the same for ``v``) inside ``C``,
    0 outside. Smooth: ``dV_r/du_j = 1/2 (phi'(d_j,left) - phi'(d_j,right))`` and
    ``dV_r/dv_j = 1/2 (phi'(d_j,top) - phi'(d_j,bottom))``.
    """
    uc = np.asarray(uc, dtype=float)
    vc = np.asarray(vc, dtype=float)
    d = lim.edge_distances(uc, vc)
    a = np.broadcast_to(lim.alpha if alpha_je is None else np.asarray(alpha_je, dtype=float), d.shape)
    g = np.zeros(2 * uc.size)
    if barrier == "smooth":
        dphi = smooth_barrier_term(d, a)[1]
        g[0::2] = 0.5 * (dphi[:, 0] - dphi[:, 1])
        g[1::2] = 0.5 * (dphi[:, 2] - dphi[:, 3])
        return g
    _check_barrier(barrier)
    if not np.any(d <= a):
        return g
    g[0::2] = 0.5 * (1.0 / (lim.u_M - uc) + 1.0 / (lim.u_m - uc))
    g[1::2] = 0.5 * (1.0 / (lim.v_M - vc) + 1.0 / (lim.v_m - vc))
    return g


def _check_barrier(barrier: str) -> None:
    if barrier not in BARRIERS:
        raise ValueError(f"barrier must be one of {BARRIERS}, got {barrier!r}")
