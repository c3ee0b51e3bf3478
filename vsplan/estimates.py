"""What a system believes after calibration: the estimates with an injected error, in one place.

The experiment's calibrate stage (after estimating ``K`` and ``eMc``) and the sweep's scenario draw (from the
true ones) both build ``K_hat`` and ``eMc_hat`` here, from the keys of
:class:`vsplan.config.CalibrationErrorConfig` (``intrinsics_error``, ``intrinsics_model``,
``hand_eye_translation_mm``, ``hand_eye_rotation_deg``). This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.geometry import make_pose, rotvec_to_matrix


def random_unit_vector(rng: np.random.Generator) -> Array:
    """Uniform direction on the unit sphere, shape (3,)."""
    while True:
        v = rng.normal(size=3)
        n = float(np.linalg.norm(v))
        if n > 1e-9:
            return v / n


def intrinsics_factors(error: float, model: str, rng: np.random.Generator) -> Array:
    """Factors of ``(fx, fy, u0, v0)``, shape (4,): ``1 + e`` each (``"scale"``, the paper's Fig. 7), or
    ``1 +/- e`` with random signs (``"independent"``, one draw of 4 signs from ``rng``)."""
    if model == "scale":
        return np.full(4, 1.0 + error)
    return 1.0 + error * rng.choice([-1.0, 1.0], size=4)


def estimated_intrinsics(K: ArrayLike, factors: ArrayLike) -> Array:
    """``K_hat``: ``fx`` (and the skew), ``fy``, ``u0``, ``v0`` of ``K`` times ``factors`` (4,), shape (3, 3)."""
    K = np.asarray(K, dtype=float)
    f0, f1, f2, f3 = np.asarray(factors, dtype=float).tolist()
    return np.array([[K[0, 0] * f0, K[0, 1] * f0, K[0, 2] * f2],
                     [K[1, 0] * f1, K[1, 1] * f1, K[1, 2] * f3],
                     [0.0, 0.0, 1.0]])  # fmt: skip


def hand_eye_error(translation_mm: float, rotation_deg: float, direction: ArrayLike, axis: ArrayLike) -> Array:
    """``cMc_hat = eMc^-1 eMc_hat`` (4, 4): the believed camera frame, ``translation_mm`` along ``direction`` and
    ``rotation_deg`` about ``axis`` (unit vectors) from the true one."""
    R = rotvec_to_matrix(np.asarray(axis, dtype=float) * np.deg2rad(rotation_deg))
    return make_pose(R, 1e-3 * translation_mm * np.asarray(direction, dtype=float))


__all__ = ["estimated_intrinsics", "hand_eye_error", "intrinsics_factors", "random_unit_vector"]
