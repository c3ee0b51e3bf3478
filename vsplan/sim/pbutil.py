"""Conversions between 4x4 poses and PyBullet's (position, quaternion xyzw) pairs."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from vsplan._types import Array
from vsplan.geometry import make_pose


def pose_to_pos_quat(M: ArrayLike) -> tuple[list[float], list[float]]:
    """PyBullet ``(position (3,) in m, quaternion xyzw (4,))`` of a 4x4 pose."""
    M = np.asarray(M, dtype=float)
    return M[:3, 3].tolist(), Rotation.from_matrix(M[:3, :3]).as_quat().tolist()


def pos_quat_to_pose(pos: ArrayLike, quat: ArrayLike) -> Array:
    """4x4 pose from a PyBullet position (3,) in m and quaternion xyzw (4,)."""
    return make_pose(Rotation.from_quat(np.asarray(quat, dtype=float)).as_matrix(), pos)


@contextlib.contextmanager
def quiet_native_output() -> Iterator[None]:
    """Silence what PyBullet's C code prints on the process's stdout/stderr (``argv[0]=``, build time).

    Redirects file descriptors 1 and 2 to /dev/null for the duration (Python-level prints included), so
    the CLI's own output stays clean. Python's buffers are flushed first.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)
