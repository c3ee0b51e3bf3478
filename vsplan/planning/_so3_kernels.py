"""Compiled (numba) rotation kernels shared by the planner's kernels: ``exp([u theta]_x)`` and ``L_w^-1``.

One definition each for :mod:`vsplan.planning._kernels` (the path generator) and
:mod:`vsplan.planning._joint_limit_kernels` (the joint-limit term), which both import this leaf module; it
imports no other kernel module. Both follow the numpy reference operation for operation, so that the compiled
and the reference planners agree to rounding (``tests/test_planning_fast.py``,
``tests/test_planning_joint_limits.py``):

* :func:`rotvec_to_matrix` is :func:`vsplan.geometry.rotvec_to_matrix` (``scipy.spatial.transform.Rotation``);
* :func:`lw_inverse` is :func:`vsplan.geometry.Lw_inverse` (sec. 2), with ``np.sinc``'s evaluation.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from vsplan._numba import kernel_jit, key_cache_on_sources

_jit = kernel_jit


@_jit
def rotvec_to_matrix(w0: float, w1: float, w2: float, R: np.ndarray) -> None:
    """``R = exp([w]_x)`` (3, 3) from ``w = u theta`` (rad), written into ``R``.

    Same evaluation as ``scipy.spatial.transform.Rotation.from_rotvec(w).as_matrix()``: unit quaternion
    ``(w sin(theta/2)/theta, cos(theta/2))`` (Taylor series for ``theta <= 1e-3``), then the standard
    quaternion-to-matrix formula.
    """
    angle = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    angle2 = angle * angle
    if angle <= 1e-3:
        scale = 0.5 - angle2 / 48.0 + angle2 * angle2 / 3840.0
    else:
        scale = math.sin(angle / 2.0) / angle
    x = w0 * scale
    y = w1 * scale
    z = w2 * scale
    w = math.cos(angle / 2.0)
    x2 = x * x
    y2 = y * y
    z2 = z * z
    w2 = w * w
    xy = x * y
    zw = z * w
    xz = x * z
    yw = y * w
    yz = y * z
    xw = x * w
    R[0, 0] = x2 - y2 - z2 + w2
    R[0, 1] = 2.0 * (xy - zw)
    R[0, 2] = 2.0 * (xz + yw)
    R[1, 0] = 2.0 * (xy + zw)
    R[1, 1] = -x2 + y2 - z2 + w2
    R[1, 2] = 2.0 * (yz - xw)
    R[2, 0] = 2.0 * (xz - yw)
    R[2, 1] = 2.0 * (yz + xw)
    R[2, 2] = -x2 - y2 + z2 + w2


@_jit
def _sinc(x: float) -> float:
    """``sin(x) / x`` evaluated as ``np.sinc(x / pi)`` does (``x != 0``)."""
    y = np.pi * (x / np.pi)
    return math.sin(y) / y


@_jit
def lw_inverse(w0: float, w1: float, w2: float, Li: np.ndarray) -> None:
    r"""``Lw^-1`` (3, 3) of ``u theta = (w0, w1, w2)`` (rad), sec. 2, into ``Li``.

    .. math:: L_w^{-1} = I_3 - \frac{\theta}{2}\,\mathrm{sinc}^2\frac{\theta}{2}\,[u]_\times
              + (1 - \mathrm{sinc}\,\theta)\,[u]_\times^2

    :func:`vsplan.geometry.Lw_inverse` (sign of the first-order term as decided there by finite differences;
    ``[u]_x^2`` as the matrix product of the reference).
    """
    theta = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    for r in range(3):
        for c in range(3):
            Li[r, c] = 1.0 if r == c else 0.0
    if theta < 1e-12:
        return
    ux = w0 / theta
    uy = w1 / theta
    uz = w2 / theta
    s = _sinc(0.5 * theta)
    c1 = 0.5 * theta * (s * s)
    c2 = 1.0 - _sinc(theta)
    U = ((0.0, -uz, uy), (uz, 0.0, -ux), (-uy, ux, 0.0))
    for r in range(3):
        for c in range(3):
            u2 = U[r][0] * U[0][c] + U[r][1] * U[1][c] + U[r][2] * U[2][c]
            Li[r, c] = Li[r, c] - c1 * U[r][c] + c2 * u2


key_cache_on_sources(sys.modules[__name__], [])
