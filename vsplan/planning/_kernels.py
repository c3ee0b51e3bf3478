"""Compiled (numba) kernels of the fast planner: Eq. (1)-(3) and the image models of sec. 2 / Eq. (9)-(11).

Every function here is a scalar, loop-level transcription of the readable reference implementation
(:mod:`vsplan.planning.core`, :class:`~vsplan.planning.known.KnownTargetModel`,
:class:`~vsplan.planning.planar.PlanarTargetModel`), with the same equations and, wherever it is cheap, the
same order of floating-point operations, so that the two paths agree to rounding (``tests/test_planning_fast.py``):

* ``gRc = exp([u theta]_x)`` is built like :class:`scipy.spatial.transform.Rotation` (quaternion with the
  same small-angle series, then the same quaternion-to-matrix formula);
* ``Lw^-1`` is :func:`vsplan.geometry.Lw_inverse` with ``np.sinc``'s ``sin(pi x) / (pi x)`` evaluation;
* the repulsive force is ``F_r = -b J^T (dV_r/ds)^T`` with ``J = ds/dUpsilon`` formed row by row
  (``L M_Upsilon``, sec. 2 and Eq. 9-10) and never stored;
* the step policy, the final step onto the goal and the stall detector are those of
  :func:`vsplan.planning.core.generate_path`, branch for branch.

This module imports numba; :mod:`vsplan.planning.fast` imports it lazily, on the first fast plan, so that
``import vsplan.planning`` does not pay for numba. ``cache=True`` stores the machine code in
``__pycache__`` (or numba's user-wide cache when that is not writable), so a fresh process loads it instead
of compiling again. ``error_model="numpy"`` gives IEEE results (inf/nan) for divisions by zero, as numpy
does in the reference (a point reaching ``Z = 0`` without the barrier). This module imports neither
PyBullet nor MCAP.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from vsplan.planning import _joint_limit_kernels as jk
from vsplan.planning.joint_limits import TRACK_DAMPING, TRACK_MAX_STEP

#: Image models (``kind`` argument).
KNOWN = 0
PLANAR = 1

#: Status codes returned by :func:`generate_path`; :mod:`vsplan.planning.fast` maps them to
#: :class:`~vsplan.planning.result.PlanStatus` and the reference's messages.
ITERATION_CAP = 0
CONVERGED = 1
ZERO_FORCE = 2
STEP_COLLAPSE = 3
DEGENERATE = 4
STALL = 5
JOINT_LIMIT = 6

_jit = njit(cache=True, nogil=True, error_model="numpy")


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
    """``Lw^-1 = I - theta/2 sinc^2(theta/2) [u]_x + (1 - sinc theta) [u]_x^2`` (sec. 2), into ``Li`` (3, 3).

    :func:`vsplan.geometry.Lw_inverse` (sign of the first-order term as decided there by finite differences).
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
    # [u]_x and [u]_x^2 (the latter as the matrix product ux @ ux of the reference).
    U = ((0.0, -uz, uy), (uz, 0.0, -ux), (-uy, ux, 0.0))
    for r in range(3):
        for c in range(3):
            u2 = U[r][0] * U[0][c] + U[r][1] * U[1][c] + U[r][2] * U[2][c]
            Li[r, c] = Li[r, c] - c1 * U[r][c] + c2 * u2


@_jit
def features(
    kind: int,
    pts: np.ndarray,
    nvec: np.ndarray,
    fx: float,
    fy: float,
    u0: float,
    v0: float,
    ups: np.ndarray,
    p: np.ndarray,
    depth: np.ndarray,
    R: np.ndarray,
) -> None:
    """Planned image ``s(Upsilon)``: pixels ``p`` (N, 2), ``depth`` (N,), ``gRc`` ``R`` (3, 3), in place.

    ``kind == KNOWN`` (sec. 2): ``pts`` are the target points in the goal frame, ``cP = gRc^T (gP - gtc)``,
    ``depth = Z``. ``kind == PLANAR``: ``pts`` are ``m*_j = A^-1 p*_j`` (N, 3) and ``nvec = n*``;
    ``H = gRc^T - gRc^T t n*^T`` (Eq. 7), ``mu_j m_j = H m*_j`` (Eq. 11), ``depth = rho_j`` (Eq. 8).
    """
    t0 = ups[0]
    t1 = ups[1]
    t2 = ups[2]
    rotvec_to_matrix(ups[3], ups[4], ups[5], R)
    n = pts.shape[0]
    if kind == KNOWN:
        for j in range(n):
            d0 = pts[j, 0] - t0
            d1 = pts[j, 1] - t1
            d2 = pts[j, 2] - t2
            X = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
            Y = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
            Z = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
            p[j, 0] = fx * X / Z + u0
            p[j, 1] = fy * Y / Z + v0
            depth[j] = Z
    else:
        n0 = nvec[0]
        n1 = nvec[1]
        n2 = nvec[2]
        # R^T t, R^T n*, and H (Eq. 7) row by row.
        a0 = R[0, 0] * t0 + R[1, 0] * t1 + R[2, 0] * t2
        a1 = R[0, 1] * t0 + R[1, 1] * t1 + R[2, 1] * t2
        a2 = R[0, 2] * t0 + R[1, 2] * t1 + R[2, 2] * t2
        b0 = R[0, 0] * n0 + R[1, 0] * n1 + R[2, 0] * n2
        b1 = R[0, 1] * n0 + R[1, 1] * n1 + R[2, 1] * n2
        b2 = R[0, 2] * n0 + R[1, 2] * n1 + R[2, 2] * n2
        H00 = R[0, 0] - a0 * n0
        H01 = R[1, 0] - a0 * n1
        H02 = R[2, 0] - a0 * n2
        H10 = R[0, 1] - a1 * n0
        H11 = R[1, 1] - a1 * n1
        H12 = R[2, 1] - a1 * n2
        H20 = R[0, 2] - a2 * n0
        H21 = R[1, 2] - a2 * n1
        H22 = R[2, 2] - a2 * n2
        num = 1.0 - (n0 * t0 + n1 * t1 + n2 * t2)
        for j in range(n):
            m0 = pts[j, 0]
            m1 = pts[j, 1]
            m2 = pts[j, 2]
            h0 = m0 * H00 + m1 * H01 + m2 * H02
            h1 = m0 * H10 + m1 * H11 + m2 * H12
            h2 = m0 * H20 + m1 * H21 + m2 * H22
            x = h0 / h2
            y = h1 / h2
            depth[j] = num / (x * b0 + y * b1 + b2)
            p[j, 0] = fx * x + u0
            p[j, 1] = fy * y + v0


@_jit
def _margin(pu: float, pv: float, u0: float, v0: float, u_m: float, u_M: float, v_m: float, v_M: float) -> float:
    """Distance (px) of one point to the nearest image edge (:meth:`ImageLimits.margin`)."""
    uc = pu - u0
    vc = pv - v0
    return min(min(uc - u_m, u_M - uc), min(vc - v_m, v_M - vc))


@_jit
def repulsive_force(
    kind: int,
    d_star: float,
    fx: float,
    fy: float,
    u0: float,
    v0: float,
    u_m: float,
    u_M: float,
    v_m: float,
    v_M: float,
    alpha: float,
    b: float,
    ups: np.ndarray,
    p: np.ndarray,
    depth: np.ndarray,
    R: np.ndarray,
    Li: np.ndarray,
    g: np.ndarray,
    out: np.ndarray,
) -> None:
    """``F_r = -b J^T (dV_r/ds)^T`` (sec. 2; sec. 3.2 with Eq. 9-10) into ``out`` (6,).

    ``(dV_r/ds)`` of Eq. (3) in centred pixels, zero outside the influence region ``C``; ``J = L M_Upsilon``
    with ``L`` of Eq. (4) (known target, depth ``Z``) or of Eq. (9) (planar target, ``rho`` and ``d*``),
    both in pixels, and ``M_Upsilon = diag(d* gRc^T, Lw^-1)`` (Eq. 10; ``d* = 1`` for sec. 2). ``Li`` (3, 3)
    and ``g`` (2N,) are scratch.
    """
    n = p.shape[0]
    for c in range(6):
        out[c] = 0.0
    mmin = np.inf
    for j in range(n):
        m = _margin(p[j, 0], p[j, 1], u0, v0, u_m, u_M, v_m, v_M)
        if m < mmin or m != m:
            mmin = m
    if not mmin <= alpha:  # outside C (Eq. 3): no repulsion
        return
    nonzero = False
    for j in range(n):
        uc = p[j, 0] - u0
        vc = p[j, 1] - v0
        g[2 * j] = 0.5 * (1.0 / (u_M - uc) + 1.0 / (u_m - uc))
        g[2 * j + 1] = 0.5 * (1.0 / (v_M - vc) + 1.0 / (v_m - vc))
        if g[2 * j] != 0.0 or g[2 * j + 1] != 0.0:
            nonzero = True
    if not nonzero:
        return
    lw_inverse(ups[3], ups[4], ups[5], Li)
    acc0 = 0.0
    acc1 = 0.0
    acc2 = 0.0
    acc3 = 0.0
    acc4 = 0.0
    acc5 = 0.0
    for j in range(n):
        x = (p[j, 0] - u0) / fx
        y = (p[j, 1] - v0) / fy
        Z = depth[j]
        for row in range(2):
            # One row of L (Eq. 4 or Eq. 9) in pixels: translation part l0..l2, rotation part l3..l5.
            if kind == KNOWN:
                iz = 1.0 / Z
                if row == 0:
                    l0, l1, l2 = -iz, 0.0, x * iz
                    l3, l4, l5 = x * y, -(1.0 + x * x), y
                else:
                    l0, l1, l2 = 0.0, -iz, y * iz
                    l3, l4, l5 = 1.0 + y * y, -x * y, -x
            else:
                if row == 0:
                    l0, l1, l2 = -1.0 / Z / d_star, 0.0, x / Z / d_star
                    l3, l4, l5 = x * y, -1.0 - x * x, y
                else:
                    l0, l1, l2 = 0.0, -1.0 / Z / d_star, y / Z / d_star
                    l3, l4, l5 = 1.0 + y * y, -x * y, -x
            f = fx if row == 0 else fy
            l0 *= f
            l1 *= f
            l2 *= f
            l3 *= f
            l4 *= f
            l5 *= f
            gi = g[2 * j + row]
            # Row of J = L M_Upsilon: translation block L_v (d* gRc^T), rotation block L_w Lw^-1.
            if kind == KNOWN:
                acc0 += (l0 * R[0, 0] + l1 * R[0, 1] + l2 * R[0, 2]) * gi
                acc1 += (l0 * R[1, 0] + l1 * R[1, 1] + l2 * R[1, 2]) * gi
                acc2 += (l0 * R[2, 0] + l1 * R[2, 1] + l2 * R[2, 2]) * gi
            else:
                acc0 += (l0 * (d_star * R[0, 0]) + l1 * (d_star * R[0, 1]) + l2 * (d_star * R[0, 2])) * gi
                acc1 += (l0 * (d_star * R[1, 0]) + l1 * (d_star * R[1, 1]) + l2 * (d_star * R[1, 2])) * gi
                acc2 += (l0 * (d_star * R[2, 0]) + l1 * (d_star * R[2, 1]) + l2 * (d_star * R[2, 2])) * gi
            acc3 += (l3 * Li[0, 0] + l4 * Li[1, 0] + l5 * Li[2, 0]) * gi
            acc4 += (l3 * Li[0, 1] + l4 * Li[1, 1] + l5 * Li[2, 1]) * gi
            acc5 += (l3 * Li[0, 2] + l4 * Li[1, 2] + l5 * Li[2, 2]) * gi
    out[0] = -acc0 * b
    out[1] = -acc1 * b
    out[2] = -acc2 * b
    out[3] = -acc3 * b
    out[4] = -acc4 * b
    out[5] = -acc5 * b


@_jit
def _safe(
    p: np.ndarray,
    m_old: np.ndarray,
    p_new: np.ndarray,
    depth_new: np.ndarray,
    u0: float,
    v0: float,
    u_m: float,
    u_M: float,
    v_m: float,
    v_M: float,
    frac: float,
) -> bool:
    """Step safety rule (:func:`vsplan.planning.core._safe`): in front, inside, and a bounded displacement.

    ``m_old`` holds the margins (px) of the current points ``p``.
    """
    n = p.shape[0]
    for j in range(n):
        if depth_new[j] <= 0:
            return False
    for j in range(n):
        if _margin(p_new[j, 0], p_new[j, 1], u0, v0, u_m, u_M, v_m, v_M) <= 0:
            return False
    for j in range(n):
        disp = math.hypot(p_new[j, 0] - p[j, 0], p_new[j, 1] - p[j, 1])
        if not disp <= frac * m_old[j]:
            return False
    return True


@_jit
def _norm6(x: np.ndarray) -> float:
    s = 0.0
    for i in range(6):
        s += x[i] * x[i]
    return math.sqrt(s)


@_jit
def generate_path(
    kind: int,
    pts: np.ndarray,
    nvec: np.ndarray,
    d_star: float,
    fx: float,
    fy: float,
    u0: float,
    v0: float,
    u_m: float,
    u_M: float,
    v_m: float,
    v_M: float,
    alpha: float,
    repulsion: bool,
    a: float,
    b: float,
    step: float,
    min_step: float,
    frac: float,
    max_iterations: int,
    stall_window: int,
    stall_fraction: float,
    jl: bool,
    jO: np.ndarray,
    jA: np.ndarray,
    jrev: np.ndarray,
    jtip: np.ndarray,
    jbase: np.ndarray,
    jlo: np.ndarray,
    jhi: np.ndarray,
    jbeta: np.ndarray,
    js: float,
    jwMg: np.ndarray,
    jcMe: np.ndarray,
    jeVc: np.ndarray,
    jgain: float,
    jng: float,
    jns: float,
    Q: np.ndarray,
    FQ: np.ndarray,
    U: np.ndarray,
    P: np.ndarray,
    D: np.ndarray,
    RR: np.ndarray,
    FA: np.ndarray,
    FR: np.ndarray,
    EPS: np.ndarray,
    DIST: np.ndarray,
) -> tuple[int, int, int]:
    """Eq. (1) ``Upsilon_{k+1} = Upsilon_k + eps_k F / ||F||`` with ``F = F_a + F_r`` (Eq. 2-3), in place.

    ``U[0]`` holds ``Upsilon_0``. The per-sample outputs ``U`` (M, 6), ``P`` (M, N, 2), ``D`` (M, N),
    ``RR`` (M, 3, 3), ``FA``/``FR`` (M, 6), ``EPS`` (M,), ``DIST`` (M,) need ``M >= max_iterations + 1``
    rows. Same step policy, final step and stall detection as
    :func:`vsplan.planning.core.generate_path`. With ``jl`` (the robot: the ``j*`` arguments are
    :meth:`~vsplan.planning.joint_limits.ArmPlanningModel.kernel_data`, ``Q[0]`` the initial joints) the joints
    are tracked into ``Q`` (M, n), the joint-limit force ``F_q`` (``FQ``, M x 6) joins ``F_a + F_r`` and a
    step must keep the joints inside their limits (:func:`vsplan.planning.joint_limits.joint_step_safe`).

    Returns
    -------
    (status, k, steps)
        Status code (module constants), the iteration ``k`` at which the loop ended (``max_iterations``
        for ``ITERATION_CAP``), and the number of path samples.
    """
    npts = pts.shape[0]
    Li = np.empty((3, 3))
    g = np.empty(2 * npts)
    F = np.empty(6)
    direc = np.empty(6)
    m_cur = np.empty(npts)
    features(kind, pts, nvec, fx, fy, u0, v0, U[0], P[0], D[0], RR[0])
    EPS[0] = 0.0
    DIST[0] = _norm6(U[0])
    status = ITERATION_CAP
    k_end = max_iterations
    steps = 1
    threshold = stall_fraction * stall_window * step
    prefix_min = np.inf  # min(DIST[: steps - stall_window]), kept up to date as steps grows
    forces_done = False
    image_ok = True
    for k in range(max_iterations):
        cur = steps - 1
        nxt = steps
        ups = U[cur]
        for i in range(6):
            FA[cur, i] = -a * ups[i]
        if repulsion:
            repulsive_force(
                kind, d_star, fx, fy, u0, v0, u_m, u_M, v_m, v_M, alpha, b, ups, P[cur], D[cur], RR[cur], Li, g,
                FR[cur],
            )
        else:
            for i in range(6):
                FR[cur, i] = 0.0
        fr_any = False
        for i in range(6):
            if FR[cur, i] != 0.0:
                fr_any = True
        fq_any = False
        if jl:
            fq_any = jk.force(jO, jA, jrev, jtip, jbase, jlo, jhi, jbeta, ups, js, jeVc, Q[cur], jgain, FQ[cur])
        for j in range(npts):
            m_cur[j] = _margin(P[cur, j, 0], P[cur, j, 1], u0, v0, u_m, u_M, v_m, v_M)
        d = DIST[cur]
        if d <= step and not fr_any and not fq_any:
            # Final step straight onto the goal (Eq. (1) with eps = d).
            for i in range(6):
                U[nxt, i] = 0.0
            features(kind, pts, nvec, fx, fy, u0, v0, U[nxt], P[nxt], D[nxt], RR[nxt])
            ok = (not repulsion) or _safe(P[cur], m_cur, P[nxt], D[nxt], u0, v0, u_m, u_M, v_m, v_M, frac)
            if jl and ok:
                jk.track(jO, jA, jrev, jtip, jbase, jlo, jhi, jbeta, U[nxt], js, jwMg, jcMe, Q[cur], 1,
                         TRACK_DAMPING, TRACK_MAX_STEP, jng, jns, Q[nxt])
                ok = jk.joints_safe(Q[cur], Q[nxt], jlo, jhi, frac)
            if ok:
                EPS[nxt] = d
                DIST[nxt] = 0.0
                for i in range(6):
                    FA[nxt, i] = 0.0
                    FR[nxt, i] = 0.0
                    if jl:
                        FQ[nxt, i] = 0.0
                steps += 1
                status = CONVERGED
                k_end = k
                forces_done = True
                break
        for i in range(6):
            F[i] = FA[cur, i] + FR[cur, i]
            if jl:
                F[i] += FQ[cur, i]
        nF = _norm6(F)
        if nF == 0.0:
            status = ZERO_FORCE
            k_end = k
            forces_done = True
            break
        for i in range(6):
            direc[i] = F[i] / nF
        if not fr_any and not fq_any:
            eps = d if d < step else step
        else:
            eps = step
        collapse = False
        while True:
            for i in range(6):
                U[nxt, i] = ups[i] + eps * direc[i]
            features(kind, pts, nvec, fx, fy, u0, v0, U[nxt], P[nxt], D[nxt], RR[nxt])
            image_ok = (not repulsion) or _safe(P[cur], m_cur, P[nxt], D[nxt], u0, v0, u_m, u_M, v_m, v_M, frac)
            joints_ok = True
            if jl:
                jk.track(jO, jA, jrev, jtip, jbase, jlo, jhi, jbeta, U[nxt], js, jwMg, jcMe, Q[cur], 1,
                         TRACK_DAMPING, TRACK_MAX_STEP, jng, jns, Q[nxt])
                joints_ok = jk.joints_safe(Q[cur], Q[nxt], jlo, jhi, frac)
            if image_ok and joints_ok:
                break
            eps *= 0.5
            if eps < min_step:
                collapse = True
                break
        if collapse:
            status = JOINT_LIMIT if image_ok else STEP_COLLAPSE
            k_end = k
            forces_done = True
            break
        EPS[nxt] = eps
        DIST[nxt] = _norm6(U[nxt])
        steps += 1
        if not repulsion:
            behind = False
            for j in range(npts):
                if D[nxt, j] <= 0:
                    behind = True
            if behind:
                status = DEGENERATE
                k_end = k
                break
        W = stall_window
        if steps > W:
            v = DIST[steps - W - 1]
            if v < prefix_min:
                prefix_min = v
            wmin = np.inf
            for i in range(steps - W, steps):
                if DIST[i] < wmin:
                    wmin = DIST[i]
            if prefix_min - wmin < threshold:
                status = STALL
                k_end = k
                break
    if not forces_done:
        # Forces at the last sample (for a complete per-step record).
        last = steps - 1
        for i in range(6):
            FA[last, i] = -a * U[last, i]
        if repulsion:
            repulsive_force(
                kind, d_star, fx, fy, u0, v0, u_m, u_M, v_m, v_M, alpha, b, U[last], P[last], D[last], RR[last],
                Li, g, FR[last],
            )
        else:
            for i in range(6):
                FR[last, i] = 0.0
        if jl:
            jk.force(jO, jA, jrev, jtip, jbase, jlo, jhi, jbeta, U[last], js, jeVc, Q[last], jgain, FQ[last])
    return status, k_end, steps

