"""Validation of the planners' inputs: every refusal names the argument and what is wrong."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.camera import image_margin, validate_image_size, validate_K
from vsplan.errors import InvalidInputError, PointOutsideImageError
from vsplan.homography import check_not_collinear


def as_points(x: ArrayLike, name: str, dim: int) -> Array:
    """Float array of shape (N, dim), finite, N >= 4, or :class:`InvalidInputError` naming ``name``."""
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != dim:
        raise InvalidInputError(f"{name} must have shape (N, {dim}), got {a.shape}")
    if a.shape[0] < 4:
        raise InvalidInputError(f"{name}: at least 4 points are needed, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{name} contains NaN or inf")
    return a


def validate_views(
    s_init: ArrayLike, s_goal: ArrayLike, K: ArrayLike, image_size: ArrayLike
) -> tuple[Array, Array, Array, tuple[int, int]]:
    """Check the two views: shapes match, >= 4 finite non-collinear points inside the image, valid K."""
    K = validate_K(K)
    size = validate_image_size(image_size)
    si = as_points(s_init, "s_init", 2)
    sg = as_points(s_goal, "s_goal", 2)
    if si.shape != sg.shape:
        raise InvalidInputError(f"s_init {si.shape} and s_goal {sg.shape} must have the same shape")
    if not (0 < K[0, 2] < size[0] and 0 < K[1, 2] < size[1]):
        raise InvalidInputError(f"principal point ({K[0, 2]}, {K[1, 2]}) is outside the {size} image")
    for name, s in (("s_init", si), ("s_goal", sg)):
        m = image_margin(s, size)
        if np.any(m <= 0):
            j = int(np.argmin(m))
            raise PointOutsideImageError(
                f"{name}: point {j} at ({s[j, 0]:.1f}, {s[j, 1]:.1f}) px is outside the {size[0]}x{size[1]} image"
            )
        check_not_collinear(s, name)
    return si, sg, K, size
