"""Compiled (numba) kernels of the fast planner: Eq. (1)-(3) and the image models of sec. 2 / Eq. (9)-(11).

Every function here is a scalar, loop-level transcription of the readable reference implementation
(:mod:`vsplan.planning.core`, :class:`~vsplan.planning.known.KnownTargetModel`,
:class:`~vsplan.planning.planar.PlanarTargetModel`), with the same equations and, wherever it is cheap, the
same order of floating-point operations, so that the two paths agree to rounding (``tests/test_planning_fast.py``):

* ``gRc = exp([u theta]_x)`` and ``Lw^-1`` come from :mod:`vsplan.planning._so3_kernels` (shared with the
  joint-limit kernels), evaluated as scipy's ``Rotation`` and :func:`vsplan.geometry.Lw_inverse` do;
* ``J = ds/dUpsilon = L M_Upsilon`` (sec. 2 and Eq. 9-10) is formed row by row (:func:`jacobian`); the
  repulsive force is ``F_r = -b J^T (dV_r/ds)^T`` (:func:`repulsive_force`) and the step policy's image rate
  ``max_j ||J_j F/||F|| ||`` (:func:`image_rate`) use it;
* the barrier gradient (Eq. 3 or its smooth variant, :func:`barrier_gradient`), the step policy, the final
  step onto the goal and the stall detector are those of :func:`vsplan.planning.core.generate_path`, branch
  for branch.

This module imports numba; :mod:`vsplan.planning.fast` imports it lazily, on the first fast plan, so that
``import vsplan.planning`` does not pay for numba. ``cache=True`` stores the machine code in
``__pycache__`` (or numba's user-wide cache when that is not writable), so a fresh process loads it instead
of compiling again; the cache is keyed on the sources of every kernel module and constant it uses
(:mod:`vsplan._numba`), so an edit of any of them compiles afresh.
``error_model="numpy"`` gives IEEE results (inf/nan) for divisions by zero, as numpy
does in the reference (a point reaching ``Z = 0`` without the barrier). This module imports neither
PyBullet nor MCAP.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from vsplan import _numba as _kernel_cache
from vsplan.planning import _joint_limit_kernels as jk
from vsplan.planning import _occlusion_kernels as occk
from vsplan.planning import _so3_kernels as so3
from vsplan.planning import joint_limits as _joint_limits
from vsplan.planning import kinds as _kinds
from vsplan.planning._so3_kernels import lw_inverse, rotvec_to_matrix
from vsplan.planning.joint_limits import TRACK_DAMPING, TRACK_MAX_STEP

#: Image models (``kind`` argument): :mod:`vsplan.planning.kinds`.
KNOWN = _kinds.KNOWN
PLANAR = _kinds.PLANAR
#: Barriers (``barrier`` argument): :data:`vsplan.planning.potentials.BARRIERS`.
SMOOTH = 0
PAPER = 1

#: Status codes returned by :func:`generate_path`; :mod:`vsplan.planning.fast` maps them to
#: :class:`~vsplan.planning.result.PlanStatus` and the reference's messages.
ITERATION_CAP = 0
CONVERGED = 1
ZERO_FORCE = 2
STEP_COLLAPSE = 3
DEGENERATE = 4
STALL = 5
JOINT_LIMIT = 6
#: No step keeps the marks off the occluders / a stall while the occlusion force acts (``PlanStatus.OCCLUDED``).
OCCLUDED = 7
OCCLUDED_STALL = 8

_jit = _kernel_cache.kernel_jit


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
def jacobian(
    kind: int,
    d_star: float,
    fx: float,
    fy: float,
    u0: float,
    v0: float,
    ups: np.ndarray,
    p: np.ndarray,
    depth: np.ndarray,
    R: np.ndarray,
    Li: np.ndarray,
    J: np.ndarray,
) -> None:
    """``J = ds/dUpsilon = L M_Upsilon`` (2N, 6) into ``J``, px per Upsilon unit; ``Li`` (3, 3) is scratch.

    :func:`vsplan.planning.known.known_target_jacobian` (``L`` of Eq. 4, ``M_Upsilon`` of sec. 2) or
    :func:`vsplan.planning.planar.planar_target_jacobian` (Eq. 9-10: ``Z = rho d*``,
    ``M_Upsilon = diag(d* gRc^T, Lw^-1)``); ``d_star = 1`` for the known target.
    """
    lw_inverse(ups[3], ups[4], ups[5], Li)
    n = p.shape[0]
    for j in range(n):
        x = (p[j, 0] - u0) / fx
        y = (p[j, 1] - v0) / fy
        iz = 1.0 / (depth[j] * d_star)
        for row in range(2):
            # One row of L (Eq. 4 / Eq. 9) in pixels: translation part l0..l2, rotation part l3..l5.
            if row == 0:
                l0, l1, l2 = -iz, 0.0, x * iz
                l3, l4, l5 = x * y, -(1.0 + x * x), y
                f = fx
            else:
                l0, l1, l2 = 0.0, -iz, y * iz
                l3, l4, l5 = 1.0 + y * y, -x * y, -x
                f = fy
            l0 *= f
            l1 *= f
            l2 *= f
            l3 *= f
            l4 *= f
            l5 *= f
            r = 2 * j + row
            for c in range(3):
                J[r, c] = l0 * (d_star * R[c, 0]) + l1 * (d_star * R[c, 1]) + l2 * (d_star * R[c, 2])
                J[r, 3 + c] = l3 * Li[0, c] + l4 * Li[1, c] + l5 * Li[2, c]


@_jit
def _dphi(d: float, alpha: float) -> float:
    """``phi'(d)`` of the smooth barrier term (:func:`vsplan.planning.potentials.smooth_barrier_term`)."""
    if d <= 0.0:
        return -np.inf
    x = d / alpha
    if x < 1.0:
        t = 1.0 - x
        return -(t * t) / d
    return 0.0


@_jit
def barrier_gradient(
    barrier: int,
    u0: float,
    v0: float,
    u_m: float,
    u_M: float,
    v_m: float,
    v_M: float,
    alpha_je: np.ndarray,
    p: np.ndarray,
    g: np.ndarray,
) -> bool:
    """``(dV_r/ds)^T`` (2N,) of Eq. (3) (``PAPER``) or its C2 variant (``SMOOTH``) into ``g``, 1/px.

    :func:`vsplan.planning.potentials.repulsive_gradient_s` with the per-point, per-edge influence distances
    ``alpha_je`` (N, 4). Returns whether ``g`` has a non-zero entry.
    """
    n = p.shape[0]
    nonzero = False
    if barrier == SMOOTH:
        for j in range(n):
            uc = p[j, 0] - u0
            vc = p[j, 1] - v0
            g[2 * j] = 0.5 * (_dphi(uc - u_m, alpha_je[j, 0]) - _dphi(u_M - uc, alpha_je[j, 1]))
            g[2 * j + 1] = 0.5 * (_dphi(vc - v_m, alpha_je[j, 2]) - _dphi(v_M - vc, alpha_je[j, 3]))
            if g[2 * j] != 0.0 or g[2 * j + 1] != 0.0:
                nonzero = True
        return nonzero
    in_c = False
    for j in range(n):
        uc = p[j, 0] - u0
        vc = p[j, 1] - v0
        if (
            uc - u_m <= alpha_je[j, 0]
            or u_M - uc <= alpha_je[j, 1]
            or vc - v_m <= alpha_je[j, 2]
            or v_M - vc <= alpha_je[j, 3]
        ):
            in_c = True
    for j in range(n):
        if in_c:
            uc = p[j, 0] - u0
            vc = p[j, 1] - v0
            g[2 * j] = 0.5 * (1.0 / (u_M - uc) + 1.0 / (u_m - uc))
            g[2 * j + 1] = 0.5 * (1.0 / (v_M - vc) + 1.0 / (v_m - vc))
        else:
            g[2 * j] = 0.0
            g[2 * j + 1] = 0.0
        if g[2 * j] != 0.0 or g[2 * j + 1] != 0.0:
            nonzero = True
    return nonzero


@_jit
def repulsive_force(J: np.ndarray, g: np.ndarray, b: float, nonzero: bool, out: np.ndarray) -> None:
    """``F_r = -b J^T g`` (sec. 2; sec. 3.2) into ``out`` (6,).

    :func:`vsplan.planning.core.repulsive_force_from_jacobian`; ``nonzero``: whether ``g`` has a non-zero entry.
    """
    for c in range(6):
        out[c] = 0.0
    if not nonzero:
        return
    rows = J.shape[0]
    for c in range(6):
        acc = 0.0
        for r in range(rows):
            acc += J[r, c] * g[r]
        out[c] = -acc * b


@_jit
def attractive_force(a: float, ups: np.ndarray, out: np.ndarray) -> None:
    """``F_a = -a Upsilon``, Eq. (2), into ``out`` (6,)."""
    for i in range(6):
        out[i] = -a * ups[i]


@_jit
def image_rate(J: np.ndarray, direc: np.ndarray) -> float:
    """``max_j ||J_j d||`` (px per Upsilon unit): :func:`vsplan.planning.core.image_rate`."""
    n = J.shape[0] // 2
    best = 0.0
    for j in range(n):
        a0 = 0.0
        a1 = 0.0
        for c in range(6):
            a0 += J[2 * j, c] * direc[c]
            a1 += J[2 * j + 1, c] * direc[c]
        h = math.hypot(a0, a1)
        if h > best or h != h:
            best = h
    return best


@_jit
def path_step(ups: np.ndarray, direc: np.ndarray, eps: float, out: np.ndarray) -> None:
    """``Upsilon_{k+1} = Upsilon_k + eps_k F / ||F||``, Eq. (1), into ``out`` (6,); ``direc = F / ||F||``."""
    for i in range(6):
        out[i] = ups[i] + eps * direc[i]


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
def _forces(
    kind,
    pts,
    d_star,
    fx,
    fy,
    u0,
    v0,
    u_m,
    u_M,
    v_m,
    v_M,
    alpha_je,
    barrier,
    repulsion,
    a,
    b,
    ups,
    p,
    depth,
    R,
    Li,
    J,
    g,
    fa,
    fr,
) -> bool:
    """Jacobian ``J`` and forces ``F_a``, ``F_r`` at one sample; returns whether ``F_r`` is non-zero."""
    jacobian(kind, d_star, fx, fy, u0, v0, ups, p, depth, R, Li, J)
    attractive_force(a, ups, fa)
    if repulsion:
        nz = barrier_gradient(barrier, u0, v0, u_m, u_M, v_m, v_M, alpha_je, p, g)
        repulsive_force(J, g, b, nz, fr)
    else:
        for i in range(6):
            fr[i] = 0.0
    for i in range(6):
        if fr[i] != 0.0:
            return True
    return False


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
    alpha_je: np.ndarray,
    barrier: int,
    repulsion: bool,
    a: float,
    b: float,
    step_px: float,
    min_step_px: float,
    frac: float,
    max_iterations: int,
    stall_window: int,
    stall_fraction: float,
    far_diagonals: float,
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
    occ: bool,
    oX: np.ndarray,
    ostarts: np.ndarray,
    oclear: float,
    omargin: float,
    ogain: float,
    FO: np.ndarray,
    OM: np.ndarray,
    U: np.ndarray,
    P: np.ndarray,
    D: np.ndarray,
    RR: np.ndarray,
    FA: np.ndarray,
    FR: np.ndarray,
    EPS: np.ndarray,
    DIST: np.ndarray,
    ARC: np.ndarray,
) -> tuple[int, int, int]:
    """Eq. (1) ``Upsilon_{k+1} = Upsilon_k + eps_k F / ||F||`` with ``F = F_a + F_r`` (Eq. 2-3), in place.

    ``U[0]`` holds ``Upsilon_0``. The per-sample outputs ``U`` (M, 6), ``P`` (M, N, 2), ``D`` (M, N),
    ``RR`` (M, 3, 3), ``FA``/``FR`` (M, 6), ``EPS``, ``DIST``, ``ARC`` (M,) need ``M >= max_iterations + 1``
    rows. Same step policy (``eps_k = step_px / max_j ||J_j F/||F|| ||``, halved until border-safe), final
    step and stall detection as :func:`vsplan.planning.core.generate_path`. With ``jl`` (the robot: the ``j*``
    arguments are :meth:`~vsplan.planning.joint_limits.ArmPlanningModel.kernel_data`, ``Q[0]`` the initial
    joints) the joints are tracked into ``Q`` (M, n), the joint-limit force ``F_q`` (``FQ``, M x 6) joins
    ``F_a + F_r`` and a step must keep the joints inside their limits
    (:func:`vsplan.planning.joint_limits.joint_step_safe`). With ``occ`` (the occluders: ``oX``, ``ostarts``,
    clearance, margin and gain of :meth:`~vsplan.planning.occlusion.OcclusionPotential.kernel_data`) the
    occlusion force ``F_o`` (``FO``, M x 6) joins the sum, a step must keep the marks off the silhouettes
    (:func:`vsplan.planning._occlusion_kernels.step_safe`) and ``OM`` (M,) records the smallest signed
    distance (px) of a mark to a silhouette per sample.

    Returns
    -------
    (status, k, steps)
        Status code (module constants), the iteration ``k`` at which the loop ended (``max_iterations``
        for ``ITERATION_CAP``), and the number of path samples.
    """
    npts = pts.shape[0]
    Li = np.empty((3, 3))
    J = np.empty((2 * npts, 6))
    g = np.empty(2 * npts)
    F = np.empty(6)
    direc = np.empty(6)
    m_cur = np.empty(npts)
    Tq = np.empty((4, 4))  # the tip pose and mixed Jacobian at the current joints Q[cur], computed once a step
    Jq = np.empty((6, Q.shape[1]))
    # The occluders' pairs at the current sample (c) and at the candidate (n): ``_occlusion_kernels``.
    n_occ = ostarts.shape[0] - 1
    reach = oclear + omargin
    qv_c, zv_c = np.empty((oX.shape[0], 2)), np.empty(oX.shape[0])
    qv_n, zv_n = np.empty((oX.shape[0], 2)), np.empty(oX.shape[0])
    D_c, NT_c, IE_c = np.empty((npts, n_occ)), np.empty((npts, n_occ, 3)), np.empty((npts, n_occ, 2), np.int64)
    D_n, NT_n, IE_n = np.empty((npts, n_occ)), np.empty((npts, n_occ, 3)), np.empty((npts, n_occ, 2), np.int64)
    features(kind, pts, nvec, fx, fy, u0, v0, U[0], P[0], D[0], RR[0])
    if occ:
        occk.pair_distances(fx, fy, u0, v0, U[0], RR[0], P[0], D[0], oX, ostarts, reach, qv_c, zv_c, D_c, NT_c, IE_c)
        OM[0] = occk.min_distance(D_c)
    EPS[0] = 0.0
    DIST[0] = _norm6(U[0])
    ARC[0] = 0.0
    status = ITERATION_CAP
    k_end = max_iterations
    steps = 1
    W = stall_window
    far = far_diagonals * math.hypot(u_M - u_m, v_M - v_m)
    prefix_min = np.inf  # min(DIST[: steps - W]), kept up to date as steps grows
    # min(DIST[steps - W : steps]) in O(1) per step: the indices of the window's increasing minima (a monotone
    # queue, DIST[win[head]] the window's minimum), so the stall test does not rescan W samples each step.
    win = np.empty(DIST.shape[0], dtype=np.int64)
    win[0] = 0
    head = 0
    tail = 1
    forces_done = False
    image_ok = True
    for k in range(max_iterations):
        cur = steps - 1
        nxt = steps
        ups = U[cur]
        fr_any = _forces(
            kind,
            pts,
            d_star,
            fx,
            fy,
            u0,
            v0,
            u_m,
            u_M,
            v_m,
            v_M,
            alpha_je,
            barrier,
            repulsion,
            a,
            b,
            ups,
            P[cur],
            D[cur],
            RR[cur],
            Li,
            J,
            g,
            FA[cur],
            FR[cur],
        )
        fo_any = False
        if occ:
            fo_any = occk.occlusion_force(fx, fy, u0, v0, RR[cur], Li, J, qv_c, zv_c, D_c, NT_c, IE_c, oclear, omargin,
                                        ogain, FO[cur])  # fmt: skip
        fq_any = False
        if jl:
            jk.chain_fk_jacobian(jO, jA, jrev, jtip, jbase, Q[cur], Tq, Jq)
            fq_any = jk.force_at(jlo, jhi, jbeta, Tq, Jq, ups, js, jeVc, Q[cur], jgain, FQ[cur])
        for j in range(npts):
            m_cur[j] = _margin(P[cur, j, 0], P[cur, j, 1], u0, v0, u_m, u_M, v_m, v_M)
        d = DIST[cur]
        for i in range(6):
            F[i] = FA[cur, i] + FR[cur, i]
            if occ:
                F[i] += FO[cur, i]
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
        rate = image_rate(J, direc)
        no_fr = (not fr_any) and (not fo_any) and (not fq_any)
        if no_fr and rate * d <= step_px:
            # Final step straight onto the goal (Eq. (1) with eps = d).
            for i in range(6):
                U[nxt, i] = 0.0
            features(kind, pts, nvec, fx, fy, u0, v0, U[nxt], P[nxt], D[nxt], RR[nxt])
            ok = (not repulsion) or _safe(P[cur], m_cur, P[nxt], D[nxt], u0, v0, u_m, u_M, v_m, v_M, frac)
            if jl and ok:
                jk.track_from(
                    jO,
                    jA,
                    jrev,
                    jtip,
                    jbase,
                    jlo,
                    jhi,
                    jbeta,
                    U[nxt],
                    js,
                    jwMg,
                    jcMe,
                    Q[cur],
                    Tq,
                    Jq,
                    1,
                    TRACK_DAMPING,
                    TRACK_MAX_STEP,
                    jng,
                    jns,
                    Q[nxt],
                )
                ok = jk.joints_safe(Q[cur], Q[nxt], jlo, jhi, frac)
            if occ and ok:
                occk.pair_distances(fx, fy, u0, v0, U[nxt], RR[nxt], P[nxt], D[nxt], oX, ostarts, reach, qv_n, zv_n,
                                  D_n, NT_n, IE_n)  # fmt: skip
                ok = occk.step_safe(D_c, D_n, oclear, omargin, frac)
            if ok:
                EPS[nxt] = d
                DIST[nxt] = 0.0
                ARC[nxt] = ARC[cur] + d
                for i in range(6):
                    FA[nxt, i] = 0.0
                    FR[nxt, i] = 0.0
                    if jl:
                        FQ[nxt, i] = 0.0
                    if occ:
                        FO[nxt, i] = 0.0
                if occ:
                    OM[nxt] = occk.min_distance(D_n)
                steps += 1
                status = CONVERGED
                k_end = k
                forces_done = True
                break
        eps = step_px / rate if rate > 0 else d
        if no_fr and d < eps:
            eps = d
        collapse = False
        while True:
            path_step(ups, direc, eps, U[nxt])
            features(kind, pts, nvec, fx, fy, u0, v0, U[nxt], P[nxt], D[nxt], RR[nxt])
            image_ok = (not repulsion) or _safe(P[cur], m_cur, P[nxt], D[nxt], u0, v0, u_m, u_M, v_m, v_M, frac)
            occ_ok = True
            if occ and image_ok:
                occk.pair_distances(fx, fy, u0, v0, U[nxt], RR[nxt], P[nxt], D[nxt], oX, ostarts, reach, qv_n, zv_n,
                                    D_n, NT_n, IE_n)  # fmt: skip
                occ_ok = occk.step_safe(D_c, D_n, oclear, omargin, frac)
            joints_ok = True
            if jl and image_ok and occ_ok:  # (a step the image rule rejects is halved whatever the joints do)
                jk.track_from(
                    jO,
                    jA,
                    jrev,
                    jtip,
                    jbase,
                    jlo,
                    jhi,
                    jbeta,
                    U[nxt],
                    js,
                    jwMg,
                    jcMe,
                    Q[cur],
                    Tq,
                    Jq,
                    1,
                    TRACK_DAMPING,
                    TRACK_MAX_STEP,
                    jng,
                    jns,
                    Q[nxt],
                )
                joints_ok = jk.joints_safe(Q[cur], Q[nxt], jlo, jhi, frac)
            if image_ok and occ_ok and joints_ok:
                break
            eps *= 0.5
            if not eps * rate >= min_step_px:  # NaN-safe: an infinite or undefined rate collapses too
                collapse = True
                break
        if collapse:
            status = STEP_COLLAPSE if not image_ok else (OCCLUDED if not occ_ok else JOINT_LIMIT)
            k_end = k
            forces_done = True
            break
        if occ:  # the candidate's pairs become the current sample's
            D_c[:, :] = D_n
            NT_c[:, :, :] = NT_n
            IE_c[:, :, :] = IE_n
            qv_c[:, :] = qv_n
            zv_c[:] = zv_n
            OM[nxt] = occk.min_distance(D_c)
        EPS[nxt] = eps
        DIST[nxt] = _norm6(U[nxt])
        ARC[nxt] = ARC[cur] + eps
        steps += 1
        while tail > head and DIST[win[tail - 1]] >= DIST[nxt]:
            tail -= 1
        win[tail] = nxt
        tail += 1
        if not repulsion:
            behind = False
            for j in range(npts):
                if D[nxt, j] <= 0 or math.hypot(P[nxt, j, 0] - u0, P[nxt, j, 1] - v0) > far:
                    behind = True
            if behind:
                status = DEGENERATE
                k_end = k
                break
        if steps > W:
            v = DIST[steps - W - 1]
            if v < prefix_min:
                prefix_min = v
            while win[head] < steps - W:
                head += 1
            wmin = DIST[win[head]]
            if prefix_min - wmin < stall_fraction * (ARC[steps - 1] - ARC[steps - 1 - W]):
                status = OCCLUDED_STALL if fo_any else STALL
                k_end = k
                break
    if not forces_done:
        # Forces at the last sample (for a complete per-step record).
        last = steps - 1
        _forces(
            kind,
            pts,
            d_star,
            fx,
            fy,
            u0,
            v0,
            u_m,
            u_M,
            v_m,
            v_M,
            alpha_je,
            barrier,
            repulsion,
            a,
            b,
            U[last],
            P[last],
            D[last],
            RR[last],
            Li,
            J,
            g,
            FA[last],
            FR[last],
        )
        if occ:
            occk.occlusion_force(fx, fy, u0, v0, RR[last], Li, J, qv_c, zv_c, D_c, NT_c, IE_c, oclear, omargin, ogain,
                                 FO[last])  # fmt: skip
        if jl:
            jk.force(jO, jA, jrev, jtip, jbase, jlo, jhi, jbeta, U[last], js, jeVc, Q[last], jgain, FQ[last])
    return status, k_end, steps


# The compiled code inlines the joint-limit, occlusion and rotation kernels and reads constants of ``kinds`` and
# ``joint_limits``: key its on-disk cache on all of their sources (:mod:`vsplan._numba`).
_kernel_cache.key_cache_on_sources(sys.modules[__name__], [jk, occk, so3, _joint_limits, _kinds])
