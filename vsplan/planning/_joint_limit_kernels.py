"""Compiled (numba) kernels of the joint-limit term of the plan (:mod:`vsplan.planning.joint_limits`).

Loop-level transcriptions of :class:`vsplan.kinematics.KinematicChain` (forward kinematics, geometric
Jacobian), :meth:`~vsplan.planning.joint_limits.ArmPlanningModel.track` (damped Newton on the flange pose with
the null-space descent of ``V_q`` for a redundant arm), ``JointLimitPotential.gradient`` and
``ArmPlanningModel.force`` (``F_q = -b_q M^T eVc^T (eJ^+)^T grad V_q``), for the compiled path generator.
``tests/test_planning_joint_limits.py`` checks them against the numpy reference. Small matrix products and the
6x6 solves are written out (numba's BLAS/LAPACK calls cost more than the arithmetic at this size). The path
generator computes the chain's kinematics once per path step, at the current joints, and hands them to the
force (:func:`force_at`) and to every tried joint update of the step (:func:`track_from`).

The chain is passed as arrays (:meth:`vsplan.planning.joint_limits.ArmPlanningModel.kernel_data`): ``origins``
(n, 4, 4), ``axes`` (n, 3), ``revolute`` (n,) bool, ``tip`` (4, 4), ``base`` (4, 4). Rotations (``exp``,
``Lw^-1``) come from :mod:`vsplan.planning._so3_kernels`, shared with the planner's kernel. This module imports
neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from vsplan import _numba as _kernel_cache
from vsplan.planning import _so3_kernels as so3
from vsplan.planning._so3_kernels import lw_inverse, rotvec_to_matrix

_jit = _kernel_cache.kernel_jit


@_jit
def joints_safe(q: np.ndarray, q_new: np.ndarray, lower: np.ndarray, upper: np.ndarray, frac: float) -> bool:
    """:func:`vsplan.planning.joint_limits.joint_step_safe`: inside the limits, each joint moving by at most
    ``frac`` of its distance to its nearest limit."""
    for i in range(q.shape[0]):
        m = min(q[i] - lower[i], upper[i] - q[i])
        m_new = min(q_new[i] - lower[i], upper[i] - q_new[i])
        if not m_new > 0.0 or not abs(q_new[i] - q[i]) <= frac * m:
            return False
    return True


@_jit
def _axis_angle(ax: np.ndarray, angle: float, R: np.ndarray) -> None:
    """``R = exp([ax]_x angle)`` for a unit axis (Rodrigues), into ``R`` (3, 3)."""
    rotvec_to_matrix(ax[0] * angle, ax[1] * angle, ax[2] * angle, R)


@_jit
def _mul44(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """``out = A @ B`` for rigid 4x4 transforms (last row 0 0 0 1), without BLAS (too slow at this size)."""
    for r in range(3):
        a0 = A[r, 0]
        a1 = A[r, 1]
        a2 = A[r, 2]
        for c in range(4):
            out[r, c] = a0 * B[0, c] + a1 * B[1, c] + a2 * B[2, c]
        out[r, 3] += A[r, 3]
    out[3, 0] = 0.0
    out[3, 1] = 0.0
    out[3, 2] = 0.0
    out[3, 3] = 1.0


@_jit
def chain_fk_jacobian(
    origins: np.ndarray,
    axes: np.ndarray,
    revolute: np.ndarray,
    tip: np.ndarray,
    base: np.ndarray,
    q: np.ndarray,
    T: np.ndarray,
    Jm: np.ndarray,
) -> None:
    """Tip pose ``T`` (4, 4) and mixed Jacobian ``Jm`` (6, n) (velocity of the tip origin, angular velocity,
    world axes) at ``q`` (:meth:`vsplan.kinematics.KinematicChain.jacobian`, ``frame="mixed"``)."""
    n = q.shape[0]
    A = base.copy()
    B = np.empty((4, 4))
    zs = np.empty((n, 3))
    ps = np.empty((n, 3))
    R = np.empty((3, 3))
    M = np.eye(4)
    for i in range(n):
        _mul44(A, origins[i], B)
        for r in range(3):
            zs[i, r] = B[r, 0] * axes[i, 0] + B[r, 1] * axes[i, 1] + B[r, 2] * axes[i, 2]
            ps[i, r] = B[r, 3]
        if revolute[i]:
            _axis_angle(axes[i], q[i], R)
            for r in range(3):
                for c in range(3):
                    M[r, c] = R[r, c]
                M[r, 3] = 0.0
        else:
            for r in range(3):
                for c in range(3):
                    M[r, c] = 1.0 if r == c else 0.0
                M[r, 3] = axes[i, r] * q[i]
        _mul44(B, M, A)
    _mul44(A, tip, T)
    for i in range(n):
        z = zs[i]
        if revolute[i]:
            dx = T[0, 3] - ps[i, 0]
            dy = T[1, 3] - ps[i, 1]
            dz = T[2, 3] - ps[i, 2]
            Jm[0, i] = z[1] * dz - z[2] * dy
            Jm[1, i] = z[2] * dx - z[0] * dz
            Jm[2, i] = z[0] * dy - z[1] * dx
            Jm[3, i] = z[0]
            Jm[4, i] = z[1]
            Jm[5, i] = z[2]
        else:
            Jm[0, i] = z[0]
            Jm[1, i] = z[1]
            Jm[2, i] = z[2]
            Jm[3, i] = 0.0
            Jm[4, i] = 0.0
            Jm[5, i] = 0.0


@_jit
def _aat(J: np.ndarray) -> np.ndarray:
    """``J J^T`` (m, m) of a small (m, n) matrix, without BLAS."""
    m, n = J.shape
    A = np.empty((m, m))
    for i in range(m):
        for j in range(i + 1):
            acc = 0.0
            for k in range(n):
                acc += J[i, k] * J[j, k]
            A[i, j] = acc
            A[j, i] = acc
    return A


@_jit
def _mv(J: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``J x`` without BLAS."""
    m, n = J.shape
    y = np.empty(m)
    for i in range(m):
        acc = 0.0
        for k in range(n):
            acc += J[i, k] * x[k]
        y[i] = acc
    return y


@_jit
def _mtv(J: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``J^T x`` without BLAS."""
    m, n = J.shape
    y = np.zeros(n)
    for i in range(m):
        xi = x[i]
        for k in range(n):
            y[k] += J[i, k] * xi
    return y


@_jit
def _spd_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``A^-1 b`` for a small symmetric positive-definite ``A`` (m, m) by Cholesky (no LAPACK call overhead)."""
    m = A.shape[0]
    L = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = math.sqrt(acc) if acc > 0 else np.nan
            else:
                L[i, j] = acc / L[j, j]
    y = np.empty(m)
    for i in range(m):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
    x = np.empty(m)
    for i in range(m - 1, -1, -1):
        acc = y[i]
        for k in range(i + 1, m):
            acc -= L[k, i] * x[k]
        x[i] = acc / L[i, i]
    return x


@_jit
def _rotvec(R: np.ndarray, out: np.ndarray) -> None:
    """``u theta`` of a rotation matrix (quaternion route, robust for every angle), into ``out`` (3,)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        w = 0.25 * s
        x = (R[2, 1] - R[1, 2]) / s
        y = (R[0, 2] - R[2, 0]) / s
        z = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        w = (R[2, 1] - R[1, 2]) / s
        x = 0.25 * s
        y = (R[0, 1] + R[1, 0]) / s
        z = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        w = (R[0, 2] - R[2, 0]) / s
        x = (R[0, 1] + R[1, 0]) / s
        y = 0.25 * s
        z = (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        w = (R[1, 0] - R[0, 1]) / s
        x = (R[0, 2] + R[2, 0]) / s
        y = (R[1, 2] + R[2, 1]) / s
        z = 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    nv = math.sqrt(x * x + y * y + z * z)
    if nv < 1e-300:
        out[0] = 2.0 * x
        out[1] = 2.0 * y
        out[2] = 2.0 * z
        return
    ang = 2.0 * math.atan2(nv, w)
    out[0] = ang * x / nv
    out[1] = ang * y / nv
    out[2] = ang * z / nv


@_jit
def potential_gradient(q: np.ndarray, lower: np.ndarray, upper: np.ndarray, beta: np.ndarray, g: np.ndarray) -> bool:
    """``grad V_q`` into ``g`` (n,) (:meth:`JointLimitPotential.gradient`); returns whether any entry is != 0."""
    anyg = False
    for i in range(q.shape[0]):
        dl = q[i] - lower[i]
        du = upper[i] - q[i]
        d = dl if dl < du else du
        g[i] = 0.0
        if d < beta[i]:
            sign = 1.0 if dl <= du else -1.0
            g[i] = -(1.0 / d - 1.0 / beta[i]) / (d * d) * sign if d > 0 else np.nan
            anyg = True
    return anyg


@_jit
def flange_pose_of(ups: np.ndarray, scale: float, wMg: np.ndarray, cMe: np.ndarray, out: np.ndarray) -> None:
    """``wMe(Upsilon) = wMg [exp([u theta]_x) | s t] cMe`` into ``out`` (4, 4)."""
    G = np.eye(4)
    R = np.empty((3, 3))
    rotvec_to_matrix(ups[3], ups[4], ups[5], R)
    G[:3, :3] = R
    for r in range(3):
        G[r, 3] = scale * ups[r]
    H = np.empty((4, 4))
    _mul44(wMg, G, H)
    _mul44(H, cMe, out)


@_jit
def track_from(
    origins: np.ndarray,
    axes: np.ndarray,
    revolute: np.ndarray,
    tip: np.ndarray,
    base: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    beta: np.ndarray,
    ups: np.ndarray,
    scale: float,
    wMg: np.ndarray,
    cMe: np.ndarray,
    q_prev: np.ndarray,
    T0: np.ndarray,
    Jm0: np.ndarray,
    iterations: int,
    damping: float,
    max_step: float,
    null_gain: float,
    null_step: float,
    q_out: np.ndarray,
) -> None:
    """:meth:`ArmPlanningModel.track` into ``q_out`` (n,), given the tip pose ``T0`` (4, 4) and the mixed
    Jacobian ``Jm0`` (6, n) at ``q_prev`` (:func:`chain_fk_jacobian`; read, not written).

    Damped Newton on the flange pose residual ``e``: ``dq = J^T (J J^T + mu^2 I)^-1 e`` from ``q_prev``, on the
    first iteration of a redundant arm plus the null-space descent ``-(I - J^+ J) k grad V_q`` (at most
    ``null_step``), each step at most ``max_step`` per joint.
    """
    n = q_prev.shape[0]
    W = np.empty((4, 4))
    flange_pose_of(ups, scale, wMg, cMe, W)
    T1 = np.empty((4, 4))
    Jm1 = np.empty((6, n))
    e = np.empty(6)
    w = np.empty(3)
    g = np.empty(n)
    Rd = np.empty((3, 3))
    q = q_prev.copy()
    for it in range(iterations):
        if it == 0:
            T = T0
            Jm = Jm0
        else:
            chain_fk_jacobian(origins, axes, revolute, tip, base, q, T1, Jm1)
            T = T1
            Jm = Jm1
        for r in range(3):
            e[r] = W[r, 3] - T[r, 3]
        for r in range(3):
            for c in range(3):
                Rd[r, c] = W[r, 0] * T[c, 0] + W[r, 1] * T[c, 1] + W[r, 2] * T[c, 2]  # W_R T_R^T
        _rotvec(Rd, w)
        for r in range(3):
            e[3 + r] = w[r]
        en = 0.0
        for r in range(6):
            en += e[r] * e[r]
        if math.sqrt(en) < 1e-13:
            break
        A = _aat(Jm)
        for r in range(6):
            A[r, r] += damping * damping
        dq = _mtv(Jm, _spd_solve(A, e))
        if it == 0 and n > 6:
            if potential_gradient(q, lower, upper, beta, g):
                for i in range(n):
                    if g[i] != g[i]:
                        g[i] = 0.0
                z = -null_gain * (g - _mtv(Jm, _spd_solve(_aat(Jm), _mv(Jm, g))))
                nz = 0.0
                for i in range(n):
                    if abs(z[i]) > nz:
                        nz = abs(z[i])
                if nz > null_step:
                    z *= null_step / nz
                dq += z
        big = 0.0
        for i in range(n):
            if abs(dq[i]) > big:
                big = abs(dq[i])
        if big > max_step:
            dq *= max_step / big
        q = q + dq
    q_out[:] = q


@_jit
def track(
    origins: np.ndarray,
    axes: np.ndarray,
    revolute: np.ndarray,
    tip: np.ndarray,
    base: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    beta: np.ndarray,
    ups: np.ndarray,
    scale: float,
    wMg: np.ndarray,
    cMe: np.ndarray,
    q_prev: np.ndarray,
    iterations: int,
    damping: float,
    max_step: float,
    null_gain: float,
    null_step: float,
    q_out: np.ndarray,
) -> None:
    """:meth:`ArmPlanningModel.track` into ``q_out`` (n,) (:func:`track_from` with the kinematics at ``q_prev``)."""
    n = q_prev.shape[0]
    T0 = np.empty((4, 4))
    Jm0 = np.empty((6, n))
    chain_fk_jacobian(origins, axes, revolute, tip, base, q_prev, T0, Jm0)
    track_from(
        origins,
        axes,
        revolute,
        tip,
        base,
        lower,
        upper,
        beta,
        ups,
        scale,
        wMg,
        cMe,
        q_prev,
        T0,
        Jm0,
        iterations,
        damping,
        max_step,
        null_gain,
        null_step,
        q_out,
    )


@_jit
def track_straight_path(
    origins: np.ndarray,
    axes: np.ndarray,
    revolute: np.ndarray,
    tip: np.ndarray,
    base: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    beta: np.ndarray,
    ups0: np.ndarray,
    lams: np.ndarray,
    scale: float,
    wMg: np.ndarray,
    cMe: np.ndarray,
    q0: np.ndarray,
    iterations: int,
    damping: float,
    max_step: float,
    q_out: np.ndarray,
) -> None:
    """Joints at the end of the straight path ``Upsilon = lam_k Upsilon_0`` (``lams`` (m,), in order), tracked
    sample by sample from ``q0`` by :func:`track` (no null-space motion), into ``q_out`` (n,)
    (:meth:`vsplan.planning.joint_limits.JointLimitSettings.model`)."""
    q = q0.copy()
    for lam in lams:
        track(
            origins,
            axes,
            revolute,
            tip,
            base,
            lower,
            upper,
            beta,
            lam * ups0,
            scale,
            wMg,
            cMe,
            q,
            iterations,
            damping,
            max_step,
            0.0,
            0.0,
            q_out,
        )
        q[:] = q_out
    q_out[:] = q


@_jit
def force_at(
    lower: np.ndarray,
    upper: np.ndarray,
    beta: np.ndarray,
    T: np.ndarray,
    Jm: np.ndarray,
    ups: np.ndarray,
    scale: float,
    eVc: np.ndarray,
    q: np.ndarray,
    gain: float,
    out: np.ndarray,
) -> bool:
    """:func:`force` given the tip pose ``T`` (4, 4) and the mixed Jacobian ``Jm`` (6, n) at ``q``
    (:func:`chain_fk_jacobian`)."""
    n = q.shape[0]
    g = np.empty(n)
    for c in range(6):
        out[c] = 0.0
    if not potential_gradient(q, lower, upper, beta, g):
        return False
    eJ = np.empty((6, n))
    for r in range(3):
        for c in range(n):
            eJ[r, c] = T[0, r] * Jm[0, c] + T[1, r] * Jm[1, c] + T[2, r] * Jm[2, c]
            eJ[3 + r, c] = T[0, r] * Jm[3, c] + T[1, r] * Jm[4, c] + T[2, r] * Jm[5, c]
    # (eJ^+)^T g = (eJ eJ^T)^-1 eJ g   (full row rank; the square case is eJ^-T g)
    y = _mtv(eVc, _spd_solve(_aat(eJ), _mv(eJ, g)))
    Mt = np.zeros((6, 6))
    Rc = np.empty((3, 3))
    rotvec_to_matrix(ups[3], ups[4], ups[5], Rc)
    Li = np.empty((3, 3))
    lw_inverse(ups[3], ups[4], ups[5], Li)
    for r in range(3):
        for c in range(3):
            Mt[r, c] = scale * Rc[r, c]  # (s gRc^T)^T
            Mt[3 + r, 3 + c] = Li[c, r]
    f = _mv(Mt, y)
    nonzero = False
    for c in range(6):
        out[c] = -gain * f[c]
        if out[c] != 0.0:
            nonzero = True
    return nonzero


@_jit
def force(
    origins: np.ndarray,
    axes: np.ndarray,
    revolute: np.ndarray,
    tip: np.ndarray,
    base: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    beta: np.ndarray,
    ups: np.ndarray,
    scale: float,
    eVc: np.ndarray,
    q: np.ndarray,
    gain: float,
    out: np.ndarray,
) -> bool:
    """``F_q = -b_q M_Upsilon^T eVc^T (eJ^+)^T grad V_q`` into ``out`` (6,); returns whether it is nonzero
    (the kinematics at ``q`` computed only where ``grad V_q != 0``)."""
    n = q.shape[0]
    g = np.empty(n)
    if not potential_gradient(q, lower, upper, beta, g):
        for c in range(6):
            out[c] = 0.0
        return False
    T = np.empty((4, 4))
    Jm = np.empty((6, n))
    chain_fk_jacobian(origins, axes, revolute, tip, base, q, T, Jm)
    return force_at(lower, upper, beta, T, Jm, ups, scale, eVc, q, gain, out)


# Key the on-disk cache on this file and the rotation kernels it compiles in (:mod:`vsplan._numba`).
_kernel_cache.key_cache_on_sources(sys.modules[__name__], [so3])
