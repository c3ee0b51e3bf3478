"""Potential fields of the planner: the attractive parabola (Eq. 2) and the field-of-view barrier (Eq. 3).

The repulsive potential is written in principal-point-centred pixel coordinates ``(u - u0, v - v0)``,
so the image limits are ``u_m = -u0 < 0 < u_M = width - u0`` and ``v_m = -v0 < 0 < v_M = height - v0``.
This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array


def attractive_potential(upsilon: ArrayLike, a: float = 1.0) -> float:
    """``V_a = 1/2 a ||Upsilon - Upsilon_g||^2`` with ``Upsilon_g = 0`` (sec. 2)."""
    u = np.asarray(upsilon, dtype=float)
    return 0.5 * a * float(u @ u)


def attractive_force(upsilon: ArrayLike, a: float = 1.0) -> Array:
    """``F_a = -grad V_a = -a Upsilon``, Eq. (2); shape (6,)."""
    return -a * np.asarray(upsilon, dtype=float)


@dataclass(frozen=True)
class ImageLimits:
    """Image limits in principal-point-centred pixels and the barrier's influence distance.

    Attributes
    ----------
    u_m, u_M, v_m, v_M : float
        ``u_m = -u0``, ``u_M = width - u0``, ``v_m = -v0``, ``v_M = height - v0`` (px); ``u_m < 0 < u_M``.
    alpha : float
        Distance of influence of the image edges (px), Eq. (3).
    """

    u_m: float
    u_M: float
    v_m: float
    v_M: float
    alpha: float

    @classmethod
    def from_intrinsics(cls, K: ArrayLike, image_size: tuple[int, int], alpha: float) -> ImageLimits:
        """Limits of a ``width x height`` image whose principal point is ``(K[0,2], K[1,2])``."""
        K = np.asarray(K, dtype=float)
        w, h = image_size
        u0, v0 = float(K[0, 2]), float(K[1, 2])
        if not (0.0 < u0 < w and 0.0 < v0 < h):
            raise ValueError(f"principal point ({u0}, {v0}) must lie inside the {w}x{h} image")
        if not alpha > 0:
            raise ValueError(f"alpha must be > 0 px, got {alpha}")
        return cls(-u0, w - u0, -v0, h - v0, float(alpha))

    def margin(self, uc: Array, vc: Array) -> Array:
        """Distance (px) of centred points to the nearest edge, shape (N,) -> (N,); negative outside."""
        return np.minimum(np.minimum(uc - self.u_m, self.u_M - uc), np.minimum(vc - self.v_m, self.v_M - vc))


def in_influence_region(uc: Array, vc: Array, lim: ImageLimits) -> bool:
    """Whether ``s`` is in the set ``C`` of Eq. (3): some point within ``alpha`` of an image edge.

    The printed definition (``u_j in [u_m alpha] cap [u_M - alpha u_M]``) is read as
    ``u_j in [u_m, u_m + alpha] cup [u_M - alpha, u_M]`` (and the same for ``v``).
    """
    return bool(np.min(lim.margin(uc, vc)) <= lim.alpha)


def repulsive_potential(uc: ArrayLike, vc: ArrayLike, lim: ImageLimits) -> float:
    """Field-of-view barrier ``V_r(s)``, Eq. (3).

    ``V_r = 1/2 log prod_j 1 / ((1 - u_j/u_M)(1 - u_j/u_m)(1 - v_j/v_M)(1 - v_j/v_m))`` if ``s`` is in ``C``
    (:func:`in_influence_region`), 0 otherwise; ``+inf`` if a point is on or outside an edge.

    Parameters
    ----------
    uc, vc : array_like, shape (N,)
        Principal-point-centred pixel coordinates.
    lim : ImageLimits
    """
    uc = np.asarray(uc, dtype=float)
    vc = np.asarray(vc, dtype=float)
    if np.min(lim.margin(uc, vc)) <= 0:
        return float("inf")
    if not in_influence_region(uc, vc, lim):
        return 0.0
    f = (1 - uc / lim.u_M) * (1 - uc / lim.u_m) * (1 - vc / lim.v_M) * (1 - vc / lim.v_m)
    return -0.5 * float(np.sum(np.log(f)))


def repulsive_gradient_s(uc: ArrayLike, vc: ArrayLike, lim: ImageLimits) -> Array:
    """``(dV_r/ds)^T`` of Eq. (3), shape (2N,) ordered ``(u_1, v_1, ..., u_N, v_N)``, in 1/px.

    ``dV_r/du_j = 1/2 (1/(u_M - u_j) + 1/(u_m - u_j))`` (and the same for ``v``) inside ``C``, 0 outside.
    """
    uc = np.asarray(uc, dtype=float)
    vc = np.asarray(vc, dtype=float)
    g = np.zeros(2 * uc.size)
    if not in_influence_region(uc, vc, lim):
        return g
    g[0::2] = 0.5 * (1.0 / (lim.u_M - uc) + 1.0 / (lim.u_m - uc))
    g[1::2] = 0.5 * (1.0 / (lim.v_M - vc) + 1.0 / (lim.v_m - vc))
    return g
