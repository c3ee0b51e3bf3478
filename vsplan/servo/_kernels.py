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

* :func:`tracking_frames`: whole closed-loop frames of the plant and the tracking law in one call
  (:mod:`vsplan.servo.compiled`; the law's :func:`vsplan.control._kernels.tracking_frame`).

All are bit for bit the float arithmetic of the references (``tests/test_servo_projection.py``,
``tests/test_servo_compiled.py``); the product ``cP = wRc^T (wP - wtc)``, which numpy hands to BLAS, goes to BLAS
here too (numba's ``np.dot``). The cache is keyed on this file's and the tracking law's kernels' sources
(:mod:`vsplan._numba`).

This module imports numba (the plant imports it when it is built) and neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from vsplan import _numba as _kernel_cache
from vsplan.control import _kernels as _control_kernels

_jit = _kernel_cache.kernel_jit
_tracking_frame = _control_kernels.tracking_frame
_observed_tracking_frame = _control_kernels.observed_tracking_frame
_PLAN_DEPTHS, _PLANE_DEPTHS = _control_kernels.PLAN_DEPTHS, _control_kernels.PLANE_DEPTHS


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


@_jit
def _camera_marks(wP: np.ndarray, M: np.ndarray, D: np.ndarray, R: np.ndarray, cP: np.ndarray) -> None:
    """``cP = (wP - wtc) wRc`` (N, 3) of the pose ``M`` (4, 4) into ``cP``, ``D`` (N, 3) and ``R`` (3, 3) scratch: the
    plant's ``ProjectionPlant._camera_points`` (the same subtraction, the product through BLAS as numpy's)."""
    for j in range(wP.shape[0]):
        for c in range(3):
            D[j, c] = wP[j, c] - M[c, 3]
    for a in range(3):
        for b in range(3):
            R[a, b] = M[a, b]
    np.dot(D, R, cP)


@_jit
def _observed_frame(p: np.ndarray, blk: np.ndarray, cst: np.ndarray, xi: np.ndarray, w: np.ndarray, P: np.ndarray,
                    x_prev: np.ndarray, T_prev: np.ndarray, have: np.ndarray, x: np.ndarray, L: np.ndarray,
                    out: np.ndarray, lam: float, gain: float, carry: float, tracking: bool, mode: int,
                    w_keep: np.ndarray, P_keep: np.ndarray) -> bool:  # fmt: skip
    """The tracking law's unstamped frame with the depth observer
    (``TrajectoryTrackingIBVS._observed_frame``'s compiled branch): the observer corrected with the previous
    measurement and twist when both are set, then the frame. False, with ``w``, ``P`` as they were (kept in
    ``w_keep``, ``P_keep``), where the law's reference path takes over (a coordinate not finite, the compiled
    update declined, the frame singular)."""
    w_keep[:] = w
    P_keep[:] = P
    observe = have[0] and have[1]
    used = _observed_tracking_frame(p, blk, cst, xi, w, P, x_prev, T_prev, x, L, out, lam, gain, carry, tracking,
                                    mode, observe)  # fmt: skip
    if used < 0:
        w[:] = w_keep
        P[:] = P_keep
        return False
    return True


@_jit
def tracking_frames(k0: int, k_stop: int, wP: np.ndarray, wMc: np.ndarray, pc: np.ndarray, lc: np.ndarray,
                    goal: np.ndarray, packed: np.ndarray, carry_k: np.ndarray, cst: np.ndarray, cc: np.ndarray,
                    mode: int, xi: np.ndarray, final: np.ndarray, w_k: np.ndarray, L_k: np.ndarray, P_obs: np.ndarray,
                    x_prev: np.ndarray, T_prev: np.ndarray, have: np.ndarray, S: np.ndarray, M: np.ndarray,
                    T: np.ndarray, E: np.ndarray, O: np.ndarray) -> int:  # fmt: skip
    r"""Closed-loop frames ``k0, k0 + 1, ...`` of the projection plant and the tracking law, compiled; returns the
    first frame not run (``k_stop`` at most): the frame that may end the run or leaves the common case.

    .. math:: \mathbf{s}_k = \pi(\mathbf{K}\, {}^c\mathbf{M}_w\, {}^w\mathbf{P}), \quad \mathbf{T}_k \text{ of
              Eq. (14)-(16)}, \quad {}^w\mathbf{M}_c \leftarrow {}^w\mathbf{M}_c \exp(\Delta t [\mathbf{T}_k])

    Per frame, what :func:`vsplan.servo.loop.run_servo` does with a noise-free
    :class:`~vsplan.servo.projection.ProjectionPlant` and an unstamped
    :class:`~vsplan.control.trajectory_tracking.TrajectoryTrackingIBVS` (plan or measured model depths, or the
    depth observer's plane), with the same functions (:func:`project_marks`, :func:`max_sq_dist`,
    :func:`vsplan.control._kernels.tracking_frame` / :func:`~vsplan.control._kernels.observed_tracking_frame`,
    :func:`integrate_twist`, the camera points through BLAS as numpy): bit for bit. The frame is left to the loop,
    untouched, where a mark is lost, the error exceeds ``max_err`` or is NaN, the camera is near ``max_dist``, the
    reference has ended with the error within ``tol_px`` (convergence possible), ``k`` reaches the timeout, the
    law declines (a non-finite or singular frame) or the twist is not finite: the loop's own rules decide there.

    ``pc`` (8,): ``fx, fy, u0, v0`` (px), the loss margin (px), the image ``w, h`` (px), ``dt`` (s); ``lc`` (7,):
    ``tol_px``, ``max_err`` (px), ``max_dist`` (m), the timeout frame, the target origin (3,) (m); ``goal`` (N, 2)
    px; ``packed``, ``cst``: the law's :func:`~vsplan.control._kernels.pack_frame_rows` (K_end + 1 rows) and
    :func:`~vsplan.control._kernels.pack_constants`; ``carry_k`` (K_end + 1,) the carry factors; ``cc`` (8,):
    ``lambda, lambda_I`` tracking, then final, ``lambda_I`` of the carry's rule, its ratio, ``K_end``, and the
    frame the law's reference started at (its frame ``k - cc[7]``). In place: ``wMc`` (4, 4), the integral ``xi``
    (6,), ``final`` (1,) (the final phase's integral restarted), ``w_k`` (3,) (the observer's plane, or scratch),
    ``L_k`` (2N, 6) scratch; with the observer (``mode`` plane depths) its ``P_obs`` (3, 3), the previous
    measurement ``x_prev`` (N, 2) and twist ``T_prev`` (6,) and ``have`` (2,) whether each is set; per frame ``k``
    the record ``S[k]`` (N, 2) px, ``M[k]`` (4, 4) the pose measured at, ``T[k]`` (6,), ``E[k]`` the feature error
    (px), ``O[k]`` the law's output (18 + 2N,).
    """
    n = wP.shape[0]
    n2 = 2 * n
    D, R, cP, p = np.empty((n, 3)), np.empty((3, 3)), np.empty((n, 3)), np.empty((n, 2))
    out = np.empty(O.shape[1])
    xz = np.zeros(6)
    fx, fy, u0, v0, r, w, h, dt = pc[0], pc[1], pc[2], pc[3], pc[4], pc[5], pc[6], pc[7]
    tol_px, max_err, max_dist, k_timeout = lc[0], lc[1], lc[2], int(lc[3])
    k_end, k_off = int(cc[6]), int(cc[7])
    observer = mode == _PLANE_DEPTHS
    x = np.empty((n, 2))
    w_keep, P_keep = np.empty(3), np.empty((3, 3))
    k = k0
    while k < k_stop and k < k_timeout:
        _camera_marks(wP, wMc, D, R, cP)
        if not project_marks(cP, fx, fy, u0, v0, r, w, h, p):
            break
        err = math.sqrt(max_sq_dist(p, goal))
        dx, dy, dz = wMc[0, 3] - lc[4], wMc[1, 3] - lc[5], wMc[2, 3] - lc[6]
        if not err <= max_err or not math.sqrt(dx * dx + dy * dy + dz * dz) < max_dist * (1.0 - 1e-9):
            break
        kl = k - k_off  # the law's frame
        if kl >= k_end and err <= tol_px:
            break
        tracking = kl <= k_end
        kk = kl if tracking else k_end
        reset = not tracking and (kl == k_end + 1 or not final[0])
        x_in = xz if reset else xi
        lam, gain = (cc[0], cc[1]) if tracking else (cc[2], cc[3])
        carry = carry_k[kk]
        blk = packed[kk]
        if carry > 1.0 and tracking:
            ff = blk[7 * n2 : 7 * n2 + 6]
            if cc[4] * math.sqrt(np.dot(x_in, x_in)) > cc[5] * math.sqrt(np.dot(ff, ff)):
                carry = 1.0
        if observer:
            if not _observed_frame(p, blk, cst, x_in, w_k, P_obs, x_prev, T_prev, have, x, L_k, out, lam, gain,
                                   carry, tracking, _PLAN_DEPTHS if kl == 0 else mode, w_keep, P_keep):  # fmt: skip
                break
        elif _tracking_frame(p, blk, cst, x_in, w_k, L_k, out, lam, gain, carry, tracking, mode) < 0:
            break
        total, sq = 0.0, 0.0
        for i in range(6):
            total += out[i]
            sq += out[i] * out[i]
        if not (math.isfinite(total) and math.isfinite(sq)):
            if observer:  # the frame goes to the loop: the observer as it was
                w_k[:] = w_keep
                P_obs[:] = P_keep
            break
        if observer:  # the law's _observe then its frame: x_prev <- x, T_prev <- T (finite)
            x_prev[:] = x
            T_prev[:] = out[:6]
            have[0] = have[1] = True
        if reset:
            final[0] = True
        S[k] = p
        M[k] = wMc
        E[k] = err
        O[k] = out
        for i in range(6):
            T[k, i] = out[i]
            xi[i] = out[12 + i]
        integrate_twist(wMc, out[:6], dt)
        k += 1
    return k


def warmup() -> float:
    """Compile (or load from the on-disk cache) the kernels for the plant's argument types; seconds it took."""
    import time

    t0 = time.perf_counter()
    project_marks(np.array([[0.0, 0.0, 1.0]]), 800.0, 800.0, 320.0, 240.0, 0.0, 640.0, 480.0, np.empty((1, 2)))
    integrate_twist(np.eye(4), np.zeros(6), 0.04)
    max_sq_dist(np.zeros((1, 2)), np.zeros((1, 2)))
    rotation_angles(np.eye(3).reshape(1, 3, 3), np.empty(1))
    x = np.array([[-0.1, -0.1, 1.0], [0.1, -0.1, 1.0], [0.1, 0.1, 1.0], [-0.1, 0.1, 1.0]])
    goal = 800.0 * x[:, :2] + 320.0
    packed = _control_kernels.pack_frame_rows(x[:, :2].reshape(1, -1), np.zeros((1, 6, 8)), np.zeros((1, 6)),
                                              x[:, :2].reshape(1, 4, 2))  # fmt: skip
    cst = _control_kernels.pack_constants(np.full(2, 320.0), np.full(2, 1.0 / 800.0), x[:, :2], np.eye(3), 0.04, 0, 0)
    pc = np.array([800.0, 800.0, 320.0, 240.0, 0.0, 640.0, 480.0, 0.04])
    lc = np.array([0.5, 800.0, 5.0, 1.0, 0.0, 0.0, 0.0])
    cc = np.array([1.0, 0.0, 1.0, 0.0, 0.0, 0.5, 0.0, 0.0])
    for mode in (_PLAN_DEPTHS, _PLANE_DEPTHS):
        tracking_frames(0, 1, x, np.eye(4), pc, lc, goal, packed, np.ones(1), cst, cc, mode, np.zeros(6),
                        np.zeros(1, np.bool_), np.array([0.0, 0.0, 1.0]), np.empty((8, 6)), np.eye(3),
                        np.zeros((4, 2)), np.zeros(6), np.zeros(2, np.bool_), np.empty((1, 4, 2)),
                        np.empty((1, 4, 4)), np.empty((1, 6)), np.empty(1), np.empty((1, 26)))  # fmt: skip
    return time.perf_counter() - t0


# The compiled code reads this module, the tracking law's kernels and the decorator's options (:mod:`vsplan._numba`).
_kernel_cache.key_cache_on_sources(sys.modules[__name__], [_control_kernels])
