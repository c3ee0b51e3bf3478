r"""Compiled (numba) per-frame kernels of the rendering-free plant (:class:`vsplan.servo.projection.ProjectionPlant`).

* :func:`project_marks`: the pinhole projection of the marks (in the camera frame) and the test that every
  mark is in front of the camera and ``r`` px inside the image (the common frame of
  :meth:`~vsplan.servo.projection.ProjectionPlant.observe`; a frame with a lost mark takes the numpy path,
  which names the lost marks);
* :func:`max_sq_dist`, :func:`rotation_angles`: the closed loop's feature error (every frame) and the rotation
  errors of its record (:func:`vsplan.servo.loop.run_servo`);
* :func:`integrate_twist`: ``wMc <- wMc exp(dt [T])``, the compiled counterpart of
  :func:`vsplan.geometry.integrate_twist_rows` (the same operations in the same order: bit for bit,
  ``tests/test_servo_projection.py``).

All are bit for bit the float arithmetic of the references (``tests/test_servo_projection.py``); the
product ``cP = wRc^T (wP - wtc)``, which numpy hands to BLAS, stays numpy's. The cache is keyed on this file's
source (:mod:`vsplan._numba`).

This module imports numba (the plant imports it when it is built) and neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from vsplan import _numba as _kernel_cache

_jit = _kernel_cache.kernel_jit


@_jit
def project_marks(cP: np.ndarray, fx: float, fy: float, u0: float, v0: float, r: float, w: float, h: float,
                  p: np.ndarray) -> bool:  # fmt: skip
    r"""Pixels ``p`` (N, 2) of the marks ``cP`` (N, 3, camera frame, m), in place.

    .. math:: (u, v) = (f_x X / Z + u_0,\ f_y Y / Z + v_0)

    The same divide, multiply and add per coordinate as the plant's array expression (bit for bit). True if
    every mark has ``Z > 0`` and its pixel is at least ``r`` px inside ``[0, w] x [0, h]``
    (:func:`vsplan.camera.image_margin`'s test); False (``p`` partly written) at the first one that is not.
    """
    for j in range(cP.shape[0]):
        x, y, z = cP[j, 0], cP[j, 1], cP[j, 2]
        if not z > 0:
            return False
        u, v = x / z * fx + u0, y / z * fy + v0
        if not (u >= r and w - u >= r and v >= r and h - v >= r):
            return False
        p[j, 0], p[j, 1] = u, v
    return True


@_jit
def integrate_twist(M: np.ndarray, T: np.ndarray, dt: float) -> bool:
    r"""``M <- M exp(dt [T])`` in place, ``M`` (4, 4) a pose, ``T = (v, w)`` (6,) in the moving frame.

    .. math:: \mathbf{M} \leftarrow \mathbf{M} \exp\left(\Delta t \begin{bmatrix} [\boldsymbol{\omega}]_\times &
              \mathbf{v} \\ 0 & 0 \end{bmatrix}\right)

    :func:`vsplan.geometry.integrate_twist_rows` operation for operation. False (``M`` unchanged) if ``T``
    has a non-finite entry.
    """
    for i in range(6):
        if not math.isfinite(T[i]):
            return False
    vx, vy, vz, wx, wy, wz = T[0] * dt, T[1] * dt, T[2] * dt, T[3] * dt, T[4] * dt, T[5] * dt
    th2 = wx * wx + wy * wy + wz * wz
    if th2 < 1e-16:
        a, b, c = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        s, co = math.sin(th), math.cos(th)
        a, b, c = s / th, (1.0 - co) / th2, (th - s) / (th2 * th)
    xx, yy, zz = -(wy * wy + wz * wz), -(wx * wx + wz * wz), -(wx * wx + wy * wy)
    xy, xz, yz = wx * wy, wx * wz, wy * wz
    r00, r01, r02 = 1.0 + b * xx, -a * wz + b * xy, a * wy + b * xz
    r10, r11, r12 = a * wz + b * xy, 1.0 + b * yy, -a * wx + b * yz
    r20, r21, r22 = -a * wy + b * xz, a * wx + b * yz, 1.0 + b * zz
    ux = (1.0 + c * xx) * vx + (-b * wz + c * xy) * vy + (b * wy + c * xz) * vz
    uy = (b * wz + c * xy) * vx + (1.0 + c * yy) * vy + (-b * wx + c * yz) * vz
    uz = (-b * wy + c * xz) * vx + (b * wx + c * yz) * vy + (1.0 + c * zz) * vz
    for i in range(3):
        m0, m1, m2, m3 = M[i, 0], M[i, 1], M[i, 2], M[i, 3]
        M[i, 0] = m0 * r00 + m1 * r10 + m2 * r20
        M[i, 1] = m0 * r01 + m1 * r11 + m2 * r21
        M[i, 2] = m0 * r02 + m1 * r12 + m2 * r22
        M[i, 3] = m0 * ux + m1 * uy + m2 * uz + m3
    return True


@_jit
def max_sq_dist(p: np.ndarray, q: np.ndarray) -> float:
    r"""``max_j |p_j - q_j|^2`` (px^2) of two (N, 2) point sets: the closed loop's feature error squared.

    .. math:: \max_j \left((u_j - u^*_j)^2 + (v_j - v^*_j)^2\right)

    :func:`vsplan.servo.loop._max_sq_dist`'s operations in its order (bit for bit), NaN included: a NaN term makes
    the result NaN.
    """
    m = 0.0
    for j in range(p.shape[0]):
        du = p[j, 0] - q[j, 0]
        dv = p[j, 1] - q[j, 1]
        d2 = du * du + dv * dv
        if d2 > m or d2 != d2:
            m = d2
    return m


@_jit
def rotation_angles(D: np.ndarray, out: np.ndarray) -> None:
    r"""Rotation angles (rad) of the rotation matrices ``D`` (F, 3, 3) into ``out`` (F,), accurate near 0 and pi.

    .. math:: \theta = \operatorname{atan2}\left(\tfrac12 \lVert (d_{21} - d_{12}, d_{02} - d_{20},
              d_{10} - d_{01}) \rVert,\ \tfrac12 (\operatorname{tr} \mathbf{D} - 1)\right)

    :func:`vsplan.servo.loop._angle_of`'s operations in its order, with the C library's ``atan2`` that
    ``math.atan2`` calls (bit for bit): the closed loop's rotation error of every frame, in its ``_finish``.
    """
    for i in range(D.shape[0]):
        c = 0.5 * (D[i, 0, 0] + D[i, 1, 1] + D[i, 2, 2] - 1.0)
        sx, sy, sz = D[i, 2, 1] - D[i, 1, 2], D[i, 0, 2] - D[i, 2, 0], D[i, 1, 0] - D[i, 0, 1]
        out[i] = math.atan2(0.5 * math.sqrt(sx * sx + sy * sy + sz * sz), c)


def warmup() -> float:
    """Compile (or load from the on-disk cache) the kernels for the plant's argument types; seconds it took."""
    import time

    t0 = time.perf_counter()
    project_marks(np.array([[0.0, 0.0, 1.0]]), 800.0, 800.0, 320.0, 240.0, 0.0, 640.0, 480.0, np.empty((1, 2)))
    integrate_twist(np.eye(4), np.zeros(6), 0.04)
    max_sq_dist(np.zeros((1, 2)), np.zeros((1, 2)))
    rotation_angles(np.eye(3).reshape(1, 3, 3), np.empty(1))
    return time.perf_counter() - t0


# The compiled code reads only this module and the decorator's options (:mod:`vsplan._numba`).
_kernel_cache.key_cache_on_sources(sys.modules[__name__], [])
