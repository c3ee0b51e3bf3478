"""Conversions between 4x4 poses and PyBullet's (position, quaternion xyzw) pairs."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from vsplan.geometry import make_pose

Array = NDArray[np.float64]


def pose_to_pos_quat(M: ArrayLike) -> tuple[list[float], list[float]]:
    """PyBullet ``(position (3,) in m, quaternion xyzw (4,))`` of a 4x4 pose."""
    M = np.asarray(M, dtype=float)
    return M[:3, 3].tolist(), Rotation.from_matrix(M[:3, :3]).as_quat().tolist()


def pos_quat_to_pose(pos: ArrayLike, quat: ArrayLike) -> Array:
    """4x4 pose from a PyBullet position (3,) in m and quaternion xyzw (4,)."""
    return make_pose(Rotation.from_quat(np.asarray(quat, dtype=float)).as_matrix(), pos)
