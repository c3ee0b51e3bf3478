"""Rigid-body geometry: SE(3) poses, theta-u rotation vectors and the Jacobians of the paper.

Conventions (see ``docs/DESIGN.md``): ``aMb`` is the 4x4 pose of frame ``b`` expressed in frame ``a``;
``aRb``, ``atb`` its rotation and translation. Rotation vectors are ``u * theta`` (radians), built
through :class:`scipy.spatial.transform.Rotation`. A velocity screw ``T = (v, w)`` (m/s, rad/s) is
expressed in the moving frame (the camera frame for visual servoing), as in the interaction matrix.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from vsplan._types import Array
from vsplan.errors import NotRigidError


def seq_matmul(A: ArrayLike, B: ArrayLike) -> Array:
    """Matrix product ``A @ B`` with every entry summed in index order ``k = 0, 1, ...``.

    Shapes (m, k) x (k, n) -> (m, n); a 1-D ``A`` or ``B`` is a row or column vector (the result is then
    1-D). BLAS (``@``) may fuse or reorder the sums; the planner's compiled kernel sums in order, and a
    rounding difference grows along a planned path. With this product the planner's readable reference and
    its kernel agree to the last bit (``tests/test_planning_fast.py``).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    a2 = A if A.ndim == 2 else A[None, :]
    b2 = B if B.ndim == 2 else B[:, None]
    out = (a2[:, :, None] * b2[None, :, :]).sum(axis=1)
    if A.ndim == 1:
        out = out[0]
    if B.ndim == 1:
        out = out[..., 0]
    return out


def skew(w: ArrayLike) -> Array:
    """Antisymmetric cross-product matrix ``[w]_x``.

    Parameters
    ----------
    w : array_like, shape (3,)

    Returns
    -------
    ndarray, shape (3, 3)
        ``skew(w) @ x == np.cross(w, x)``.
    """
    x, y, z = np.asarray(w, dtype=float).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotvec_to_matrix(thetau: ArrayLike) -> Array:
    """Rotation matrix ``exp([u theta]_x)``, shape (3, 3), from ``u theta`` (rad), shape (3,)."""
    return Rotation.from_rotvec(np.asarray(thetau, dtype=float).reshape(3)).as_matrix()


def matrix_to_rotvec(R: ArrayLike) -> Array:
    """``u theta`` (rad), shape (3,), with ``theta`` in [0, pi], of a rotation matrix, shape (3, 3)."""
    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_rotvec()


def fast_matrix_to_rotvec(R: ArrayLike) -> Array:
    r"""``u theta`` (rad), shape (3,), ``theta`` in [0, pi], of a rotation matrix (3, 3): scipy's algorithm on floats.

    The per-frame conversion of the controllers (2.5D VS, PBVS), where :func:`matrix_to_rotvec`'s
    ``Rotation`` object costs ~30x the arithmetic. The same steps as ``Rotation.from_matrix(R).as_rotvec()``:
    the quaternion by Shepperd's method (from the largest of ``trace R, R_00, R_11, R_22``, which keeps the
    square root away from 0), normalized, with ``q_w >= 0``, then

    .. math:: \theta = 2\,\mathrm{atan2}(\lVert \mathbf{q}_v \rVert, q_w), \qquad
              \mathbf{u}\theta = \frac{\theta}{\sin(\theta/2)} \mathbf{q}_v

    (series ``2 + theta^2/12 + 7 theta^4/2880`` for ``theta <= 1e-3``). It agrees with scipy to rounding
    (~1e-16) for rotation matrices; scipy would first project a matrix that is not orthonormal to 1e-12 onto
    SO(3), this does not (the controllers' matrices come from OpenCV's decompositions, orthonormal to ~1e-15).
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, dtype=float).tolist()
    tr = r00 + r11 + r22
    best = max(r00, r11, r22, tr)
    if best == tr:
        x, y, z, w = r21 - r12, r02 - r20, r10 - r01, 1.0 + tr
    elif best == r00:
        x, y, z, w = 1.0 - tr + 2.0 * r00, r10 + r01, r20 + r02, r21 - r12
    elif best == r11:
        x, y, z, w = r10 + r01, 1.0 - tr + 2.0 * r11, r21 + r12, r02 - r20
    else:
        x, y, z, w = r20 + r02, r21 + r12, 1.0 - tr + 2.0 * r22, r10 - r01
    nq = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0:
        nq = -nq
    x, y, z, w = x / nq, y / nq, z / nq, w / nq
    angle = 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), w)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(0.5 * angle)
    return np.array((scale * x, scale * y, scale * z))


def make_pose(R: ArrayLike, t: ArrayLike) -> Array:
    """Homogeneous transform, shape (4, 4), from a rotation (3, 3) and a translation (3,) in metres."""
    M = np.eye(4)
    M[:3, :3] = np.asarray(R, dtype=float)
    M[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return M


def pose_from_thetau(t: ArrayLike, thetau: ArrayLike) -> Array:
    """Homogeneous transform, shape (4, 4), from a translation (m) and ``u theta`` (rad)."""
    return make_pose(rotvec_to_matrix(thetau), t)


def inv_pose(M: ArrayLike) -> Array:
    """Inverse of a rigid transform, shape (4, 4): ``bMa`` from ``aMb``."""
    M = np.asarray(M, dtype=float)
    R = M[:3, :3]
    t = M[:3, 3]
    return make_pose(R.T, -R.T @ t)


def transform_points(M: ArrayLike, P: ArrayLike) -> Array:
    """Apply ``aMb`` to points expressed in ``b``: shape (N, 3) -> (N, 3), metres."""
    M = np.asarray(M, dtype=float)
    P = np.atleast_2d(np.asarray(P, dtype=float))
    return P @ M[:3, :3].T + M[:3, 3]


def check_rigid(M: ArrayLike, name: str = "transform", tol: float = 1e-6) -> Array:
    """Validate a 4x4 rigid transform and return it as a float array.

    Raises
    ------
    NotRigidError
        If ``M`` is not 4x4, not finite, its last row is not ``[0 0 0 1]``, or its rotation block is
        not orthonormal with determinant +1 (within ``tol``). The message names ``name``.
    """
    M = np.asarray(M, dtype=float)
    if M.shape != (4, 4):
        raise NotRigidError(f"{name}: expected a 4x4 matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise NotRigidError(f"{name}: contains NaN or inf")
    # np.allclose(M[3], [0, 0, 0, 1], atol=tol) (|a - b| <= atol + rtol |b|, rtol = 1e-5) on floats, its
    # arithmetic term by term (the finite entries checked above): a tenth of its cost
    r0, r1, r2, r3 = M[3].tolist()
    if not (abs(r0) <= tol and abs(r1) <= tol and abs(r2) <= tol and abs(r3 - 1.0) <= tol + 1e-05 * 1.0):
        raise NotRigidError(f"{name}: last row must be [0 0 0 1], got {M[3].tolist()}")
    R = M[:3, :3]
    ortho = np.abs(R.T @ R - np.eye(3)).max()
    if ortho > tol or abs(np.linalg.det(R) - 1.0) > tol:
        raise NotRigidError(
            f"{name}: rotation block is not a rotation (|R^T R - I|max = {ortho:.2e}, det = {np.linalg.det(R):.6f})"
        )
    return M


def sinc(x: float) -> float:
    """Unnormalized sinc, ``sin(x) / x`` with ``sinc(0) = 1``."""
    return float(np.sinc(x / np.pi))


def Lw_inverse(thetau: ArrayLike) -> Array:
    r"""Matrix mapping ``d(u theta)/dt`` to the angular velocity in the *moving* frame, shape (3, 3) (sec. 2).

    .. math:: L_w^{-1} = \mathbf{I}_3 - \frac{\theta}{2} \mathrm{sinc}^2\left(\frac{\theta}{2}\right)
              [\mathbf{u}]_\wedge + (1 - \mathrm{sinc}\,\theta) [\mathbf{u}]_\wedge^2

    With ``R = gRc = exp([u theta]_x)`` and ``dR/dt = R [w]_x`` (``w`` in the camera frame, as in the
    interaction matrix), ``w = Lw_inverse(u theta) @ d(u theta)/dt`` where::

        Lw^-1 = I - theta/2 sinc^2(theta/2) [u]_x + (1 - sinc(theta)) [u]_x^2

    This is the paper's ``L_w^{-1}`` (sec. 2, from [11]) with the *opposite sign on the first-order term*:
    the printed sign maps to the angular velocity expressed in the goal frame (the left Jacobian of
    SO(3)). ``tests/test_geometry.py`` decides the sign by finite differences (docs/DESIGN.md, "Hazards measured").

    Parameters
    ----------
    thetau : array_like, shape (3,)
        ``u theta`` of ``gRc`` (rad).

    Returns
    -------
    ndarray, shape (3, 3)
    """
    thetau = np.asarray(thetau, dtype=float).reshape(3)
    theta = math.sqrt(thetau[0] * thetau[0] + thetau[1] * thetau[1] + thetau[2] * thetau[2])
    if theta < 1e-12:
        return np.eye(3)
    ux = skew(thetau / theta)
    ux2 = seq_matmul(ux, ux)  # [u]_x^2, summed in order (as the planner's kernel)
    return np.eye(3) - 0.5 * theta * sinc(0.5 * theta) ** 2 * ux + (1.0 - sinc(theta)) * ux2


def Lw(thetau: ArrayLike) -> Array:
    """Inverse of :func:`Lw_inverse`: ``d(u theta)/dt = Lw @ w``, shape (3, 3) (Malis' ``L_w``).

    ``Lw = I + theta/2 [u]_x + (1 - sinc(theta) / sinc^2(theta/2)) [u]_x^2``, written out on floats
    (``[u]_x^2 = u u^T - I``; the 2.5D controller evaluates it on every frame).
    """
    x, y, z = np.asarray(thetau, dtype=float).reshape(3).tolist()
    theta = math.sqrt(x * x + y * y + z * z)
    if theta < 1e-12:
        return np.eye(3)
    x, y, z = x / theta, y / theta, z / theta
    h = 0.5 * theta
    s2 = math.sin(h) / h
    k = 1.0 - (math.sin(theta) / theta) / (s2 * s2)
    hx, hy, hz = h * x, h * y, h * z
    return np.array((
        (1.0 - k * (y * y + z * z), -hz + k * x * y, hy + k * x * z),
        (hz + k * x * y, 1.0 - k * (x * x + z * z), -hx + k * y * z),
        (-hy + k * x * z, hx + k * y * z, 1.0 - k * (x * x + y * y)),
    ))  # fmt: skip


def M_upsilon(thetau: ArrayLike, R_gc: ArrayLike, d_star: float = 1.0) -> Array:
    r"""Jacobian ``M_Upsilon = dr/dUpsilon``, shape (6, 6): camera screw per ``dUpsilon`` (sec. 2, Eq. (4); Eq. 10).

    .. math:: \mathbf{M}_\Upsilon(d^*) = \begin{bmatrix} d^* {}^g\mathbf{R}_c^T & \mathbf{0}_{3\times 3} \\
              \mathbf{0}_{3\times 3} & L_w^{-1} \end{bmatrix} \qquad (10)

    Sec. 2 (``d_star = 1``, ``Upsilon = [gtc, u theta]``) and Eq. (10) (``Upsilon = [gtc / d*, u theta]``)::

        M = [[d* gRc^T, 0], [0, Lw^-1]]

    so that the camera velocity screw ``T = (v, w)`` in the camera frame is ``T = M @ dUpsilon/dt``.
    ``Lw^-1`` is :func:`Lw_inverse` (sign of its first-order term corrected, see there).

    Parameters
    ----------
    thetau : array_like, shape (3,)
        ``u theta`` of ``gRc`` (rad).
    R_gc : array_like, shape (3, 3)
        ``gRc``.
    d_star : float
        ``d*`` in metres for Eq. (10); 1 for the sec. 2 parameterization.
    """
    M = np.zeros((6, 6))
    M[:3, :3] = d_star * np.asarray(R_gc, dtype=float).T
    M[3:, 3:] = Lw_inverse(thetau)
    return M


def twist_transform(aMb: ArrayLike) -> Array:
    """Velocity twist transform ``aVb``, shape (6, 6): maps a screw (v, w) in ``b`` to one in ``a``.

    ``aVb = [[aRb, [atb]_x aRb], [0, aRb]]`` (for frames rigidly attached to each other).
    """
    aMb = np.asarray(aMb, dtype=float)
    R = aMb[:3, :3]
    t = aMb[:3, 3]
    V = np.zeros((6, 6))
    V[:3, :3] = R
    V[:3, 3:] = skew(t) @ R
    V[3:, 3:] = R
    return V


def integrate_twist(M: ArrayLike, T: ArrayLike, dt: float) -> Array:
    r"""Pose after moving for ``dt`` (s) at the constant screw ``T = (v, w)`` (6,), expressed in the moving frame.

    The exact exponential map of SE(3), ``M @ exp(dt [T])``, written out (the one SE(3) exponential of
    vsplan; the plants call it once per control period). With ``w dt = theta u``:

    .. math::

        R = I + a [w]_\times + b [w]_\times^2, \quad V = I + b [w]_\times + c [w]_\times^2, \quad
        a = \frac{\sin\theta}{\theta},\ b = \frac{1 - \cos\theta}{\theta^2},\
        c = \frac{\theta - \sin\theta}{\theta^3}

    (their series near 0), and the step is ``[R | V v dt]``. ``M`` is ``wMc`` (4, 4); returns (4, 4).

    The 3x3 products are written out on Python floats (``[w]_x^2 = w w^T - |w|^2 I``): called once per frame,
    numpy's per-call cost of the dozen tiny array operations was ~4x the arithmetic. The result equals the
    matrix form up to the rounding of the sums (a few 1e-16 relative; BLAS orders and fuses them differently).
    """
    return np.array(integrate_twist_rows(np.asarray(M, dtype=float).tolist(),
                                         np.asarray(T, dtype=float).reshape(6).tolist(), dt))  # fmt: skip


#: The rows of a 4x4 pose as Python floats.
Rows4 = tuple[tuple[float, float, float, float], ...]


def integrate_twist_rows(M: list[list[float]] | Rows4, T: list[float], dt: float) -> Rows4:
    """:func:`integrate_twist` on Python floats (the same arithmetic; that function converts and calls this one).

    The readable reference of the projection plant's compiled step, :func:`vsplan.servo._kernels.integrate_twist`,
    which follows it operation for operation (held equal bit for bit by ``tests/test_servo_projection.py``).

    Parameters
    ----------
    M : sequence of 4 sequences of 4 floats
        The rows of ``wMc`` (m).
    T : sequence of 6 floats
        The screw ``(v, w)`` (m/s, rad/s), in the moving frame.
    dt : float
        Duration (s).

    Returns
    -------
    tuple of 4 tuples of 4 floats
        The rows of ``wMc exp(dt [T])``.
    """
    (m00, m01, m02, m03), (m10, m11, m12, m13), (m20, m21, m22, m23), last = M
    vx, vy, vz, wx, wy, wz = [x * dt for x in T]
    th2 = wx * wx + wy * wy + wz * wz
    if th2 < 1e-16:
        a, b, c = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        s, co = math.sin(th), math.cos(th)
        a, b, c = s / th, (1.0 - co) / th2, (th - s) / (th2 * th)
    # [w]_x^2 = w w^T - |w|^2 I
    xx, yy, zz = -(wy * wy + wz * wz), -(wx * wx + wz * wz), -(wx * wx + wy * wy)
    xy, xz, yz = wx * wy, wx * wz, wy * wz
    # R = I + a W + b W^2 (rows)
    r00, r01, r02 = 1.0 + b * xx, -a * wz + b * xy, a * wy + b * xz
    r10, r11, r12 = a * wz + b * xy, 1.0 + b * yy, -a * wx + b * yz
    r20, r21, r22 = -a * wy + b * xz, a * wx + b * yz, 1.0 + b * zz
    # u = V v dt, V = I + b W + c W^2
    ux = (1.0 + c * xx) * vx + (-b * wz + c * xy) * vy + (b * wy + c * xz) * vz
    uy = (b * wz + c * xy) * vx + (1.0 + c * yy) * vy + (-b * wx + c * yz) * vz
    uz = (-b * wy + c * xz) * vx + (b * wx + c * yz) * vy + (1.0 + c * zz) * vz
    return (
        (m00 * r00 + m01 * r10 + m02 * r20, m00 * r01 + m01 * r11 + m02 * r21, m00 * r02 + m01 * r12 + m02 * r22,
         m00 * ux + m01 * uy + m02 * uz + m03),
        (m10 * r00 + m11 * r10 + m12 * r20, m10 * r01 + m11 * r11 + m12 * r21, m10 * r02 + m11 * r12 + m12 * r22,
         m10 * ux + m11 * uy + m12 * uz + m13),
        (m20 * r00 + m21 * r10 + m22 * r20, m20 * r01 + m21 * r11 + m22 * r21, m20 * r02 + m21 * r12 + m22 * r22,
         m20 * ux + m21 * uy + m22 * uz + m23),
        tuple(last),
    )  # fmt: skip


def pose_error(aMb: ArrayLike, aMc: ArrayLike) -> tuple[float, float]:
    """Translation (m) and rotation (rad) distance between two poses of the same reference frame."""
    D = inv_pose(aMb) @ np.asarray(aMc, dtype=float)
    return float(np.linalg.norm(D[:3, 3])), float(np.linalg.norm(matrix_to_rotvec(D[:3, :3])))
