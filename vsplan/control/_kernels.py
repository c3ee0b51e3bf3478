r"""Compiled (numba) per-frame kernels of the trajectory-tracking law, Eq. (4), (5) and (14)-(16).

Each function is a scalar, loop-level transcription of a readable reference that stays in the code, called
for the common frame (every mark measured, no time stamp) where numpy's per-call cost on (2N, 6) arrays
dominates:

* :func:`tracking_step`: one frame of :meth:`vsplan.control.trajectory_tracking.TrajectoryTrackingIBVS.twist`
  (Eq. 14-16 with the integral term): normalization with ``K_hat``, ``e = x - x*_k``, the feedback's
  ``L-hat_k`` (Eq. 4, :func:`interaction_matrix`, reference :func:`vsplan.camera.interaction_matrix`) at the
  depths measured in the image (:func:`model_depths`, reference
  :meth:`vsplan.control.model_depths.ModelPlaneDepths.depths`) or given by the plane of the depth observer,
  its pseudo-inverse by the normal equations (:func:`pinv_normal`, reference
  :func:`vsplan.control.base.pinv_full_rank`), then ``T``;
* :func:`tracking_frame`: :func:`tracking_step` on packed arguments (:func:`pack_frame_rows`,
  :func:`pack_constants`) with the integral's carry, and :func:`observed_tracking_frame`: the depth observer's
  correction (:func:`observer_update`) and that frame in one call (what the tracking law calls per frame);
* :func:`homography_normalized`, :func:`scale_and_sign`, :func:`choose_candidate`: the 2.5D controller's per-frame
  homography, its scale and sign and the choice of its decomposition (:class:`vsplan.control.servo25d.Servo25D`;
  references in :mod:`vsplan.homography`, bit for bit);
* :func:`motion_with_known_normal`, :func:`fit_motion_to_points`: the 2.5D controller's motion with the plane normal
  held (references :func:`vsplan.homography.motion_with_known_normal`,
  :func:`vsplan.control.servo25d.fit_motion_to_points`; the SVD is LAPACK's through numba, the least squares a
  Householder QR where the reference calls LAPACK's ``gelsd``: they agree to rounding);
* :func:`homography_4_points`: Eq. (5) through four correspondences (reference
  :func:`vsplan.homography.homography_4_points`, the same operations in the same order);
* :func:`observer_update`: one prediction and correction of the plane observer (reference
  :meth:`vsplan.control.depth_observer.PlaneDepthObserver._update_general`).

The elementwise arithmetic is the reference's, operation for operation; the matrix products and the 6x6
and (2N)x(2N) solves are loops where the reference calls BLAS and LAPACK (``dgemv``, ``dgesv``), so the
results agree to rounding, not bit for bit (``tests/test_control_kernels.py``: ~1e-15 relative on random
inputs, 1e-12 asserted). The cache is keyed on this file's source (:mod:`vsplan._numba`).

This module imports numba (the tracking law imports it when it is built) and neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from vsplan import _numba as _kernel_cache

_jit = _kernel_cache.kernel_jit

#: :func:`tracking_step`'s depth sources (``depth_mode``) and return codes.
PLAN_DEPTHS = 0
MODEL_DEPTHS = 1
PLANE_DEPTHS = 2
#: Returned by :func:`tracking_step`: some mark not measured (nothing computed: the caller takes the reference path).
NOT_MEASURED = -1
#: Returned by :func:`tracking_step`: the normal matrix of the measured-depth ``L-hat`` is singular.
SINGULAR = -2


@_jit
def _projective_basis(x1: float, y1: float, x2: float, y2: float, x3: float, y3: float, x4: float, y4: float,
                      A: np.ndarray) -> bool:  # fmt: skip
    """``A`` (3, 3) with ``A e_i ~ p_i`` and ``A (1, 1, 1) ~ p_4``, in place; False if three points are collinear
    (:func:`vsplan.homography._projective_basis`, the same operations)."""
    c11, c12, c13 = y2 - y3, x3 - x2, x2 * y3 - x3 * y2
    c21, c22, c23 = y3 - y1, x1 - x3, x3 * y1 - x1 * y3
    c31, c32, c33 = y1 - y2, x2 - x1, x1 * y2 - x2 * y1
    l1 = c11 * x4 + c12 * y4 + c13
    l2 = c21 * x4 + c22 * y4 + c23
    l3 = c31 * x4 + c32 * y4 + c33
    if (c13 + c23 + c33) * l1 * l2 * l3 == 0.0:
        return False
    A[0, 0], A[0, 1], A[0, 2] = l1 * x1, l2 * x2, l3 * x3
    A[1, 0], A[1, 1], A[1, 2] = l1 * y1, l2 * y2, l3 * y3
    A[2, 0], A[2, 1], A[2, 2] = l1, l2, l3
    return True


@_jit
def homography_4_points(ps: np.ndarray, pc: np.ndarray, H: np.ndarray) -> bool:
    r"""``H`` (3, 3) with ``mu_j pc_j = H ps_j`` through four correspondences (Eq. 5), in place.

    .. math:: \mu_j \mathbf{m}_j = \mathbf{H} \mathbf{m}_j^*, \qquad
              \mathbf{H} \propto \mathbf{B}\, \mathrm{adj}(\mathbf{A}) \qquad (5)

    :func:`vsplan.homography.homography_4_points` operation for operation (bit for bit). ``ps``, ``pc``:
    shape (4, 2). False where the reference raises ``DegenerateGeometryError`` (three collinear points, or a
    non-finite entry).
    """
    A = np.empty((3, 3))
    B = np.empty((3, 3))
    if not _projective_basis(ps[0, 0], ps[0, 1], ps[1, 0], ps[1, 1], ps[2, 0], ps[2, 1], ps[3, 0], ps[3, 1], A):
        return False
    if not _projective_basis(pc[0, 0], pc[0, 1], pc[1, 0], pc[1, 1], pc[2, 0], pc[2, 1], pc[3, 0], pc[3, 1], B):
        return False
    a, b, c = A[0, 0], A[0, 1], A[0, 2]
    d, e, f = A[1, 0], A[1, 1], A[1, 2]
    g, h, i = A[2, 0], A[2, 1], A[2, 2]
    adj = np.empty((3, 3))
    adj[0, 0], adj[0, 1], adj[0, 2] = e * i - f * h, c * h - b * i, b * f - c * e
    adj[1, 0], adj[1, 1], adj[1, 2] = f * g - d * i, a * i - c * g, c * d - a * f
    adj[2, 0], adj[2, 1], adj[2, 2] = d * h - e * g, b * g - a * h, a * e - b * d
    finite = True
    for r in range(3):
        for col in range(3):
            v = B[r, 0] * adj[0, col] + B[r, 1] * adj[1, col] + B[r, 2] * adj[2, col]
            H[r, col] = v
            finite = finite and math.isfinite(v)
    return finite


@_jit
def model_depths(ab: np.ndarray, s: np.ndarray, K_hat_inv: np.ndarray, Z: np.ndarray) -> bool:
    r"""Depths ``Z_j = mu_j / lambda-hat`` (m) of four coplanar marks seen at the pixels ``s`` (4, 2), in place.

    .. math:: \mu_j \bar{\mathbf{p}}_j = \mathbf{G} (a_j, b_j, 1)^T, \quad Z_j = \mathbf{G}_{3,:} (a_j, b_j, 1)^T
              / \lambda, \quad \lambda = \sqrt{\|\mathbf{c}_1\| \|\mathbf{c}_2\|} \qquad (5)

    with ``c_1, c_2`` the columns of ``K_hat^-1 G`` (:meth:`vsplan.control.model_depths.ModelPlaneDepths.depths`,
    its module docstring). ``ab`` (4, 2): the marks in the model plane (m). False where the reference returns
    None (no homography, or a depth not > 0).
    """
    G = np.empty((3, 3))
    if not homography_4_points(ab, s, G):
        return False
    n1 = 0.0
    n2 = 0.0
    for r in range(3):
        m0 = K_hat_inv[r, 0] * G[0, 0] + K_hat_inv[r, 1] * G[1, 0] + K_hat_inv[r, 2] * G[2, 0]
        m1 = K_hat_inv[r, 0] * G[0, 1] + K_hat_inv[r, 1] * G[1, 1] + K_hat_inv[r, 2] * G[2, 1]
        n1 += m0 * m0
        n2 += m1 * m1
    lam = math.sqrt(math.sqrt(n1) * math.sqrt(n2))
    total = 0.0
    for j in range(ab.shape[0]):
        Z[j] = ab[j, 0] * G[2, 0] + ab[j, 1] * G[2, 1] + G[2, 2]
        total += Z[j]
    sign = 1.0 if total > 0 else -1.0  # G is known up to sign: the marks are in front
    if not (math.isfinite(lam) and lam > 0):
        return False
    for j in range(ab.shape[0]):
        Z[j] = sign * Z[j] / lam
        if not Z[j] > 0:
            return False
    return True


@_jit
def model_log_depth_std(ab: np.ndarray, s: np.ndarray, K_hat_inv: np.ndarray, sigma: float, h: float) -> float:
    r"""``sigma max_j ||d log Z_j / d p||`` of :func:`model_depths` at the pixels ``s`` (4, 2), by forward differences
    of step ``h`` px (:meth:`vsplan.control.model_depths.ModelPlaneDepths.log_depth_std`, the same formula); inf
    where :func:`model_depths` gives no depths at ``s`` or a perturbed image."""
    Z0 = np.empty(4)
    if not model_depths(ab, s, K_hat_inv, Z0):
        return math.inf
    Zi = np.empty(4)
    sq = np.zeros(4)
    p = s.copy()
    for r in range(4):
        for c in range(2):
            p[r, c] = s[r, c] + h
            ok = model_depths(ab, p, K_hat_inv, Zi)
            p[r, c] = s[r, c]
            if not ok:
                return math.inf
            for j in range(4):
                d = (math.log(Zi[j]) - math.log(Z0[j])) / h
                sq[j] += d * d
    return sigma * math.sqrt(sq.max())


@_jit
def interaction_matrix(x: np.ndarray, Z: np.ndarray, L: np.ndarray) -> None:
    r"""Point interaction matrix (Eq. 4) of ``x`` (N, 2, normalized) at the depths ``Z`` (N,) into ``L`` (2N, 6).

    .. math:: \mathbf{L}(\mathbf{p}, Z) = \begin{pmatrix} -\frac{1}{Z} & 0 & \frac{x}{Z} & xy & -(1+x^2) & y \\
              0 & -\frac{1}{Z} & \frac{y}{Z} & 1+y^2 & -xy & -x \end{pmatrix} \qquad (4)

    :func:`vsplan.camera.interaction_matrix`'s few-points branch, operation for operation (bit for bit).
    """
    for j in range(x.shape[0]):
        xj, yj = x[j, 0], x[j, 1]
        iz = 1.0 / Z[j]
        r0, r1 = 2 * j, 2 * j + 1
        L[r0, 0], L[r0, 1], L[r0, 2], L[r0, 3], L[r0, 4], L[r0, 5] = -iz, 0.0, xj * iz, xj * yj, -(1.0 + xj * xj), yj
        L[r1, 0], L[r1, 1], L[r1, 2], L[r1, 3], L[r1, 4], L[r1, 5] = 0.0, -iz, yj * iz, 1.0 + yj * yj, -xj * yj, -xj


@_jit
def _lu_solve(A: np.ndarray, B: np.ndarray) -> bool:
    """Solve ``A X = B`` in place (``B`` (n, m) becomes ``X``; ``A`` is overwritten by its LU factors): Gaussian
    elimination with partial pivoting (LAPACK ``dgesv``'s algorithm, unblocked). False on an exactly zero pivot
    (where ``numpy.linalg.solve`` raises ``LinAlgError``)."""
    n = A.shape[0]
    m = B.shape[1]
    for j in range(n):
        p = j
        amax = abs(A[j, j])
        for i in range(j + 1, n):
            if abs(A[i, j]) > amax:
                amax = abs(A[i, j])
                p = i
        if amax == 0.0 or not math.isfinite(amax):
            return False
        if p != j:
            for c in range(n):
                A[j, c], A[p, c] = A[p, c], A[j, c]
            for c in range(m):
                B[j, c], B[p, c] = B[p, c], B[j, c]
        piv = A[j, j]
        for i in range(j + 1, n):
            f = A[i, j] / piv
            A[i, j] = f
            for c in range(j + 1, n):
                A[i, c] -= f * A[j, c]
            for c in range(m):
                B[i, c] -= f * B[j, c]
    for j in range(n - 1, -1, -1):
        piv = A[j, j]
        for c in range(m):
            B[j, c] /= piv
        for i in range(j):
            f = A[i, j]
            for c in range(m):
                B[i, c] -= f * B[j, c]
    return True


@_jit
def pinv_normal(L: np.ndarray, P: np.ndarray, d: np.ndarray) -> bool:
    r"""``(L^T L + diag(d))^{-1} L^T`` of a full-column-rank ``L`` (m, n) into ``P`` (n, m) (the normal equations).

    .. math:: \mathbf{L}^+_d = (\mathbf{L}^T \mathbf{L} + \mathrm{diag}(\mathbf{d}))^{-1} \mathbf{L}^T

    :func:`vsplan.control.base.pinv_damped`'s formula (``d`` (n,) >= 0; zero: ``L^+``, bit for bit), solved by
    :func:`_lu_solve`. False if the normal matrix is exactly singular (where the reference falls back to an SVD).
    """
    m, n = L.shape
    A = np.empty((n, n))
    for r in range(n):
        for c in range(n):
            acc = 0.0
            for i in range(m):
                acc += L[i, r] * L[i, c]
            A[r, c] = acc
        A[r, r] += d[r]
    for r in range(n):
        for i in range(m):
            P[r, i] = L[i, r]
    return _lu_solve(A, P)


@_jit
def tracking_step(
    s: np.ndarray,
    pp: np.ndarray,
    inv_f: np.ndarray,
    flat_ref: np.ndarray,
    P_plan: np.ndarray,
    ff: np.ndarray,
    xi: np.ndarray,
    lam: float,
    gain_i: float,
    dt: float,
    tracking: bool,
    depth_mode: int,
    x_ref: np.ndarray,
    ab: np.ndarray,
    K_hat_inv: np.ndarray,
    w: np.ndarray,
    L: np.ndarray,
    out: np.ndarray,
    d: np.ndarray,
) -> int:
    r"""One frame of the tracking law (Eq. 14-16 with the integral term) with every mark measured.

    .. math:: \mathbf{T} = \widehat{\mathbf{L}}^+ \frac{\partial \mathbf{s}^*}{\partial t}
              - \lambda\, \widehat{\mathbf{L}}_k^+ (\mathbf{x} - \mathbf{x}^*_k) - \lambda_I \boldsymbol{\xi},
              \qquad \boldsymbol{\xi} \leftarrow \boldsymbol{\xi} + \Delta t\, \widehat{\mathbf{L}}_k^+
              (\mathbf{x} - \mathbf{x}^*_k) \qquad (14)-(16)

    :meth:`vsplan.control.trajectory_tracking.TrajectoryTrackingIBVS.twist` for an unstamped frame (its documented
    compiled counterpart). ``s`` (N, 2) px; ``x = (s - pp) * inv_f`` (``NormalizedCamera.flat``); ``flat_ref``
    (2N,) ``x*_k``; ``P_plan`` (6, 2N) the plan's ``L-hat^+``; ``ff`` (6,) the feed-forward (ignored when not
    ``tracking``: the final phase has none); ``xi`` (6,) the integral; ``lam`` ``lambda`` (1/s) and ``gain_i``
    ``lambda_I`` (1/s^2) of the phase; ``depth_mode``: :data:`PLAN_DEPTHS` (``P_plan``), :data:`MODEL_DEPTHS`
    (measured in ``s`` from the model plane ``ab`` (4, 2) with ``K_hat_inv``, :func:`model_depths`) or
    :data:`PLANE_DEPTHS` (``1 / Z_j = (x*_kj, y*_kj, 1) w`` of the observer's plane ``w`` (3,)); a measured
    depth that fails (or a point behind the camera) falls back to ``P_plan``, as the reference does; a measured
    depths' ``L-hat_k^+`` is damped by ``d`` (6,) (:func:`pinv_normal`; ``P_plan`` is damped already).

    ``L`` (2N, 6) receives the measured-depth ``L-hat_k`` (when one is used). ``out`` (18 + 2N,) receives ``T``
    (6), ``-lambda_I xi`` (6), the next ``xi`` (6) and ``e`` (2N).
    Returns the depth source used (:data:`PLAN_DEPTHS` or the measured one), :data:`NOT_MEASURED` (a
    coordinate of ``e`` is not finite; nothing is written but ``e``) or :data:`SINGULAR`.
    """
    n2 = flat_ref.shape[0]
    e = out[18:]
    ee = 0.0
    for i in range(n2):
        j = i % 2
        v = (s[i // 2, j] - pp[j]) * inv_f[j] - flat_ref[i]
        e[i] = v
        ee += v * v
    if not math.isfinite(ee):
        return NOT_MEASURED
    used = PLAN_DEPTHS
    P = P_plan
    if depth_mode != PLAN_DEPTHS:
        npts = x_ref.shape[0]
        Z = np.empty(npts)
        ok = False
        if depth_mode == MODEL_DEPTHS:
            ok = model_depths(ab, s, K_hat_inv, Z)
        else:
            ok = True
            for j in range(npts):
                inv = x_ref[j, 0] * w[0] + x_ref[j, 1] * w[1] + w[2]
                if not inv > 0:
                    ok = False
                Z[j] = 1.0 / inv
        if ok:
            interaction_matrix(x_ref, Z, L)
            P = np.empty((6, n2))
            if not pinv_normal(L, P, d):
                return SINGULAR
            used = depth_mode
    for r in range(6):
        task = 0.0
        for i in range(n2):
            task += P[r, i] * e[i]
        integral = -gain_i * xi[r]
        if tracking:
            out[r] = (ff[r] - lam * task) + integral
        else:
            out[r] = -lam * task + integral
        out[6 + r] = integral
        out[12 + r] = xi[r] + dt * task
    return used


@_jit
def _frame_rows(blk: np.ndarray, n2: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The views ``x*_k`` (2N,), ``L-hat_k^+`` (6, 2N), the feed-forward (6,) and ``x*_k`` (N, 2) of one frame's
    packed row ``blk`` (``8 N2 + 6``,) (:func:`pack_frame_rows`)."""
    return (blk[:n2], blk[n2 : 7 * n2].reshape((6, n2)), blk[7 * n2 : 7 * n2 + 6],
            blk[7 * n2 + 6 : 8 * n2 + 6].reshape((n2 // 2, 2)))  # fmt: skip


def pack_frame_rows(flat_ref: np.ndarray, P: np.ndarray, ff: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
    """Every frame's ``x*_k`` (F, 2N), ``L-hat_k^+`` (F, 6, 2N), feed-forward (F, 6) and ``x*_k`` (F, N, 2) in one
    C-contiguous (F, 8 N2 + 6) array (the same floats), one row per frame for :func:`tracking_frame`."""
    f = flat_ref.shape[0]
    return np.ascontiguousarray(np.concatenate(
        (flat_ref.reshape(f, -1), P.reshape(f, -1), ff.reshape(f, -1), x_ref.reshape(f, -1)), axis=1))  # fmt: skip


def pack_constants(pp: np.ndarray, inv_f: np.ndarray, ab: np.ndarray, K_hat_inv: np.ndarray, dt: float, q: float,
                   r: float, d: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """The constants of :func:`tracking_frame` in one (30,) array: ``pp`` (2), ``inv_f`` (2), ``ab`` (4, 2),
    ``K_hat_inv`` (3, 3), ``dt``, the observer's ``q`` and ``r`` (0 without an observer), the feedback's damping
    ``d`` (6,) (default 0)."""
    d = np.zeros(6) if d is None else np.ravel(d)
    parts = (np.ravel(pp), np.ravel(inv_f), np.ravel(ab), np.ravel(K_hat_inv), [dt, q, r], d)
    return np.concatenate(parts).astype(float)


@_jit
def tracking_frame(s: np.ndarray, blk: np.ndarray, cst: np.ndarray, xi: np.ndarray, w: np.ndarray, L: np.ndarray,
                   out: np.ndarray, lam: float, gain_i: float, carry: float, tracking: bool,
                   depth_mode: int) -> int:  # fmt: skip
    r""":func:`tracking_step` on packed arguments (fewer of them: the per-call cost of a compiled function grows with
    its arguments), then the integral carried with the feed-forward: ``out[12:18] *= carry`` while ``tracking``
    (:func:`vsplan.control.trajectory_tracking.integral_carry`; the product numpy gives).

    ``blk``: the frame's row of :func:`pack_frame_rows`; ``cst``: :func:`pack_constants`. The other arguments and
    the return value are :func:`tracking_step`'s.
    """
    n2 = 2 * s.shape[0]
    flat_ref, P, ff, x_ref = _frame_rows(blk, n2)
    used = tracking_step(s, cst[0:2], cst[2:4], flat_ref, P, ff, xi, lam, gain_i, cst[21], tracking, depth_mode,
                         x_ref, cst[4:12].reshape((4, 2)), cst[12:21].reshape((3, 3)), w, L, out,
                         cst[24:30])  # fmt: skip
    if used >= 0 and tracking:
        for i in range(12, 18):
            out[i] = out[i] * carry
    return used


#: Returned by :func:`observed_tracking_frame`: a coordinate of ``x`` is not finite (nothing changed).
NOT_OBSERVED = -3
#: Returned by :func:`observed_tracking_frame`: the compiled observer update failed (nothing changed; the caller
#: updates the observer with the matrix form and calls again with ``observe`` False).
OBSERVER_FALLBACK = -4


@_jit
def observed_tracking_frame(s: np.ndarray, blk: np.ndarray, cst: np.ndarray, xi: np.ndarray, w: np.ndarray,
                            P_obs: np.ndarray, x_prev: np.ndarray, T_prev: np.ndarray, x: np.ndarray, L: np.ndarray,
                            out: np.ndarray, lam: float, gain_i: float, carry: float, tracking: bool, depth_mode: int,
                            observe: bool) -> int:  # fmt: skip
    r""":func:`tracking_frame` with the depth observer's correction first, in one call (the tracking law's
    ``_observe`` then its compiled frame).

    ``x`` (N, 2) receives the normalized measurement ``(s - pp) * inv_f`` (``NormalizedCamera.__call__``'s
    arithmetic); then, if ``observe``, :func:`observer_update` of ``w`` (3,) and ``P_obs`` (3, 3) in place with
    the previous measurement ``x_prev`` (N, 2) and the twist ``T_prev`` (6,) applied since; then
    :func:`tracking_frame` with the updated ``w``. Returns :data:`NOT_OBSERVED` or :data:`OBSERVER_FALLBACK`
    (nothing changed: the caller takes the reference path, or updates the observer itself and calls again without
    ``observe``); otherwise :func:`tracking_frame`'s code, the observer updated (if ``observe``) whatever it is.
    """
    n = s.shape[0]
    finite = True
    for j in range(n):
        for c in range(2):
            v = (s[j, c] - cst[c]) * cst[2 + c]
            x[j, c] = v
            finite = finite and math.isfinite(v)
    if not finite:
        return NOT_OBSERVED
    if observe and not observer_update(w, P_obs, x_prev.reshape(2 * n), x.reshape(2 * n), T_prev, cst[21], cst[22],
                                       cst[23]):  # fmt: skip
        return OBSERVER_FALLBACK
    return tracking_frame(s, blk, cst, xi, w, L, out, lam, gain_i, carry, tracking, depth_mode)


@_jit
def observer_update(w: np.ndarray, P: np.ndarray, x_prev: np.ndarray, x: np.ndarray, T: np.ndarray, dt: float,
                    q: float, r: float) -> bool:  # fmt: skip
    r"""One step of the plane observer's extended Kalman filter, every mark measured, ``w`` (3,) and ``P`` (3, 3)
    updated in place (:mod:`vsplan.control.depth_observer`).

    .. math:: \mathbf{w}_{k+1|k} = \mathbf{w} + \Delta t (-\boldsymbol{\omega} \times \mathbf{w}
              + \mathbf{w}\, \mathbf{w}^T \mathbf{v}), \qquad
              \dot{\mathbf{x}}_j - \mathbf{L}_\omega(\mathbf{x}_j) \boldsymbol{\omega}
              = (\mathbf{L}_v(\mathbf{x}_j) \mathbf{v})\, \bar{\mathbf{x}}_j^T \mathbf{w} \qquad (4)

    :meth:`~vsplan.control.depth_observer.PlaneDepthObserver._update_general` (prediction with the transition
    Jacobian and the process noise of :func:`~vsplan.control.depth_observer.process_noise`, correction with the
    displacement at the mid-points and the measurement noise ``r``), for ``x_prev``, ``x`` (2N,) normalized and
    ``T`` (6,). False (nothing changed) if a coordinate is not finite or a solve is singular.
    """
    n2 = x.shape[0]
    for i in range(n2):
        if not (math.isfinite(x[i]) and math.isfinite(x_prev[i])):
            return False
    a0, a1, a2 = w[0], w[1], w[2]
    v0, v1, v2, o0, o1, o2 = T[0], T[1], T[2], T[3], T[4], T[5]
    c = a0 * v0 + a1 * v1 + a2 * v2
    wp = np.empty(3)
    wp[0] = a0 + dt * (-(o1 * a2 - o2 * a1) + a0 * c)
    wp[1] = a1 + dt * (-(o2 * a0 - o0 * a2) + a1 * c)
    wp[2] = a2 + dt * (-(o0 * a1 - o1 * a0) + a2 * c)
    F = np.empty((3, 3))
    F[0, 0], F[0, 1], F[0, 2] = 1.0 + dt * (c + a0 * v0), dt * (o2 + a0 * v1), dt * (-o1 + a0 * v2)
    F[1, 0], F[1, 1], F[1, 2] = dt * (-o2 + a1 * v0), 1.0 + dt * (c + a1 * v1), dt * (o0 + a1 * v2)
    F[2, 0], F[2, 1], F[2, 2] = dt * (o1 + a2 * v0), dt * (-o0 + a2 * v1), 1.0 + dt * (c + a2 * v2)
    d0, d1, d2 = wp[0] - a0, wp[1] - a1, wp[2] - a2
    noise = q * math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    noise *= noise
    # the measurement at the mid-points: y_j = flow_j - L_w(x_m) omega, D_j = (L_v(x_m) v) (x_m, y_m, 1)
    y = np.empty(n2)
    D = np.empty((n2, 3))
    for j in range(n2 // 2):
        xm = 0.5 * (x[2 * j] + x_prev[2 * j])
        ym = 0.5 * (x[2 * j + 1] + x_prev[2 * j + 1])
        y[2 * j] = (x[2 * j] - x_prev[2 * j]) / dt - (xm * ym * o0 + -(1.0 + xm * xm) * o1 + ym * o2)
        y[2 * j + 1] = (x[2 * j + 1] - x_prev[2 * j + 1]) / dt - ((1.0 + ym * ym) * o0 + -xm * ym * o1 + -xm * o2)
        lx = -1.0 * v0 + 0.0 * v1 + xm * v2
        ly = 0.0 * v0 + -1.0 * v1 + ym * v2
        D[2 * j, 0], D[2 * j, 1], D[2 * j, 2] = lx * xm, lx * ym, lx
        D[2 * j + 1, 0], D[2 * j + 1, 1], D[2 * j + 1, 2] = ly * xm, ly * ym, ly
    # the process noise shaped to what the frame observes: Q = sigma^2 B (B + I)^-1, B = sigma^2 D^T D / r
    Bq = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(n2):
                acc += D[k, i] * D[k, j]
            Bq[i, j] = noise * acc / r
    A = Bq.copy()
    for i in range(3):
        A[i, i] += 1.0
    X = Bq.copy()
    if not _lu_solve(A, X):
        return False
    FP = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            FP[i, j] = F[i, 0] * P[0, j] + F[i, 1] * P[1, j] + F[i, 2] * P[2, j]
    Pp = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Pp[i, j] = FP[i, 0] * F[j, 0] + FP[i, 1] * F[j, 1] + FP[i, 2] * F[j, 2] + noise * 0.5 * (X[i, j] + X[j, i])
    DP = np.empty((n2, 3))
    for i in range(n2):
        for j in range(3):
            DP[i, j] = D[i, 0] * Pp[0, j] + D[i, 1] * Pp[1, j] + D[i, 2] * Pp[2, j]
    S = np.empty((n2, n2))
    for i in range(n2):
        for j in range(n2):
            S[i, j] = DP[i, 0] * D[j, 0] + DP[i, 1] * D[j, 1] + DP[i, 2] * D[j, 2] + (r if i == j else 0.0)
    Gt = DP.copy()  # solve(S, D P) = (P D^T S^-1)^T, S symmetric: the Kalman gain transposed
    if not _lu_solve(S, Gt):
        return False
    for i in range(n2):
        y[i] -= D[i, 0] * wp[0] + D[i, 1] * wp[1] + D[i, 2] * wp[2]
    for k in range(3):
        acc = 0.0
        for i in range(n2):
            acc += Gt[i, k] * y[i]
        w[k] = wp[k] + acc
    IGD = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(n2):
                acc += Gt[k, i] * D[k, j]
            IGD[i, j] = (1.0 if i == j else 0.0) - acc
    Pn = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Pn[i, j] = IGD[i, 0] * Pp[0, j] + IGD[i, 1] * Pp[1, j] + IGD[i, 2] * Pp[2, j]
    for i in range(3):
        for j in range(3):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
    return True


@_jit
def homography_normalized(s: np.ndarray, pp: np.ndarray, inv_f: np.ndarray, m_star: np.ndarray, G: np.ndarray) -> bool:
    r"""``G`` (3, 3) with ``mu_j m_j = G m*_j`` (Eq. 5) through four correspondences, ``m = (s - pp) * inv_f`` the
    current points ``s`` (4, 2) px normalized (``NormalizedCamera.__call__``'s arithmetic), in place.

    .. math:: \mathbf{m}_j = \mathbf{K}^{-1} \mathbf{p}_j, \qquad \mu_j \mathbf{m}_j = \mathbf{G}\, \mathbf{m}^*_j
              \qquad (5)

    The 2.5D controller's per-frame homography (:class:`vsplan.control.servo25d.Servo25D`), bit for bit
    :func:`vsplan.homography.homography_4_points` of the normalized points; False where it raises.
    """
    m = np.empty((4, 2))
    for j in range(4):
        for c in range(2):
            m[j, c] = (s[j, c] - pp[c]) * inv_f[c]
    return homography_4_points(m_star, m, G)


@_jit
def scale_and_sign(G: np.ndarray, sigma: float, m_star_h: np.ndarray, H: np.ndarray) -> bool:
    r"""``H = G / sigma`` (3, 3), negated if the median of the depth ratios ``(H m*_j)_3`` is negative, in place.

    .. math:: \mathbf{H} = \pm \mathbf{G} / \sigma_2(\mathbf{G}) \qquad (7)

    :func:`vsplan.homography.normalize_euclidean` after its singular value (``sigma``, numpy's), the same
    operations (bit for bit); ``m_star_h`` (N, 3) the homogeneous desired points. False (``H`` unspecified) if a
    depth ratio is NaN, where the reference's ``sorted`` has no defined order.
    """
    for r in range(3):
        for c in range(3):
            H[r, c] = G[r, c] / sigma
    n = m_star_h.shape[0]
    z = np.empty(n)
    for j in range(n):
        z[j] = H[2, 0] * m_star_h[j, 0] + H[2, 1] * m_star_h[j, 1] + H[2, 2] * m_star_h[j, 2]
        if z[j] != z[j]:
            return False
    z.sort()
    k = n // 2
    if (z[k] if n % 2 else z[k - 1] + z[k]) < 0:  # the sign of the median of the depth ratios
        for r in range(3):
            for c in range(3):
                H[r, c] = -H[r, c]
    return True


@_jit
def choose_candidate(Rs: tuple, ts: tuple, ns: tuple, m_star_h: np.ndarray, n_prior: np.ndarray,
                     normal: np.ndarray) -> int:  # fmt: skip
    r"""The choice among ``cv2.decomposeHomographyMat``'s candidates ``(R_i, t_i, n_i)`` (tuples of (3, 3), (3, 1),
    (3, 1) arrays): of those that put every point in front of both cameras, the normal closest to ``n_prior``.

    .. math:: \max_i\ \mathbf{n}_i^T \mathbf{n}_{prior} \quad \text{s.t.} \quad \mathbf{n}_i^T \mathbf{m}^*_j > 0,
              \ \left(\mathbf{R}_i \mathbf{m}^*_j / \mathbf{n}_i^T \mathbf{m}^*_j + \mathbf{t}_i\right)_3 > 0

    :func:`vsplan.homography.choose_motion`'s loops on floats, in its order (bit for bit): returns the index
    chosen (its unit normal in ``normal`` (3,)); -1 where no candidate has a defined normal (the reference returns
    None), -2 where none puts every point in front (the reference raises).
    """
    n = len(Rs)
    normals = np.empty((n, 3))
    defined = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        a, b, c = ns[i][0, 0], ns[i][1, 0], ns[i][2, 0]
        norm = math.sqrt(a * a + b * b + c * c)
        if math.isfinite(norm) and norm >= 1e-9:
            defined[i] = True
            normals[i, 0], normals[i, 1], normals[i, 2] = a / norm, b / norm, c / norm
    if not defined.any():
        return -1
    p0, p1, p2 = n_prior[0], n_prior[1], n_prior[2]
    best, best_dot = -2, -math.inf
    for i in range(n):
        if not defined[i]:
            continue
        a, b, c = normals[i, 0], normals[i, 1], normals[i, 2]
        r20, r21, r22 = Rs[i][2, 0], Rs[i][2, 1], Rs[i][2, 2]
        t2 = ts[i][2, 0]
        front = True
        for j in range(m_star_h.shape[0]):
            x, y, w = m_star_h[j, 0], m_star_h[j, 1], m_star_h[j, 2]
            nd = a * x + b * y + c * w
            if not (nd > 0 and (r20 * x + r21 * y + r22 * w) / nd + t2 > 0):
                front = False
                break
        if front:
            d = a * p0 + b * p1 + c * p2
            if d > best_dot:
                best, best_dot = i, d
    if best >= 0:
        normal[0], normal[1], normal[2] = normals[best, 0], normals[best, 1], normals[best, 2]
    return best


@_jit
def _rotvec_to_matrix(wx: float, wy: float, wz: float, R: np.ndarray) -> None:
    r"""``R`` (3, 3) ``= exp([w]_x)`` in place, through the unit quaternion as :func:`vsplan.geometry.rotvec_to_matrix`
    (scipy's ``from_rotvec(...).as_matrix()``: its small-angle series below 1e-3 rad, its products).

    .. math:: \mathbf{q} = \left(\tfrac{\sin(\theta/2)}{\theta} \mathbf{w},\ \cos(\theta/2)\right), \qquad
              \theta = \lVert \mathbf{w} \rVert
    """
    a2 = wx * wx + wy * wy + wz * wz
    angle = math.sqrt(a2)
    if angle <= 1e-3:
        scale = 0.5 - a2 / 48.0 + a2 * a2 / 3840.0
    else:
        scale = math.sin(angle / 2.0) / angle
    x, y, z, w = scale * wx, scale * wy, scale * wz, math.cos(angle / 2.0)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    R[0, 0], R[0, 1], R[0, 2] = x2 - y2 - z2 + w2, 2.0 * (xy - zw), 2.0 * (xz + yw)
    R[1, 0], R[1, 1], R[1, 2] = 2.0 * (xy + zw), -x2 + y2 - z2 + w2, 2.0 * (yz - xw)
    R[2, 0], R[2, 1], R[2, 2] = 2.0 * (xz - yw), 2.0 * (yz + xw), -x2 - y2 + z2 + w2


@_jit
def motion_with_known_normal(H: np.ndarray, n_in: np.ndarray, R: np.ndarray, t: np.ndarray, n: np.ndarray) -> bool:
    r"""``(cRg, ctg/d*)`` of ``H = R + t n^T`` (Eq. 7) for a known normal ``n_in`` (3,), into ``R`` (3, 3), ``t`` (3,),
    ``n`` (3,, the unit normal); :func:`vsplan.homography.motion_with_known_normal`'s steps (``R a = H a``,
    ``R b = H b``, ``R n = H a x H b``, the polar projection onto SO(3) by LAPACK's SVD, ``t = (H - R) n``).

    .. math:: \mathbf{R} = \mathbf{U} \operatorname{diag}(1, 1, \det \mathbf{U}\mathbf{V}^T) \mathbf{V}^T,
              \quad \mathbf{U} \boldsymbol{\Sigma} \mathbf{V}^T = [\mathbf{H}\mathbf{a}\ \ \mathbf{H}\mathbf{b}\ \
              \mathbf{H}\mathbf{a} \times \mathbf{H}\mathbf{b}] [\mathbf{a}\ \mathbf{b}\ \mathbf{n}]^T

    False (outputs partly written) where ``H`` or ``n_in`` has a non-finite entry or ``n_in`` is zero.
    """
    nn = math.sqrt(n_in[0] * n_in[0] + n_in[1] * n_in[1] + n_in[2] * n_in[2])
    if not (math.isfinite(nn) and nn > 0):
        return False
    for r in range(3):
        for c in range(3):
            if not math.isfinite(H[r, c]):
                return False
    n0, n1, n2 = n_in[0] / nn, n_in[1] / nn, n_in[2] / nn
    e0, e1 = (1.0, 0.0) if abs(n0) < 0.9 else (0.0, 1.0)
    a0, a1, a2 = n1 * 0.0 - n2 * e1, n2 * e0 - n0 * 0.0, n0 * e1 - n1 * e0  # n x e
    na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    a0, a1, a2 = a0 / na, a1 / na, a2 / na
    b0, b1, b2 = n1 * a2 - n2 * a1, n2 * a0 - n0 * a2, n0 * a1 - n1 * a0  # n x a
    M = np.empty((3, 3))
    for r in range(3):
        ha = H[r, 0] * a0 + H[r, 1] * a1 + H[r, 2] * a2
        hb = H[r, 0] * b0 + H[r, 1] * b1 + H[r, 2] * b2
        M[r, 0], M[r, 1] = ha, hb  # (H a, H b) first, the cross product below
    c0 = M[1, 0] * M[2, 1] - M[2, 0] * M[1, 1]
    c1 = M[2, 0] * M[0, 1] - M[0, 0] * M[2, 1]
    c2 = M[0, 0] * M[1, 1] - M[1, 0] * M[0, 1]
    A = np.empty((3, 3))
    for r, hc in ((0, c0), (1, c1), (2, c2)):
        ha, hb = M[r, 0], M[r, 1]
        A[r, 0] = ha * a0 + hb * b0 + hc * n0
        A[r, 1] = ha * a1 + hb * b1 + hc * n1
        A[r, 2] = ha * a2 + hb * b2 + hc * n2
    U, _, Vt = np.linalg.svd(A)
    Q = U @ Vt
    det = (Q[0, 0] * (Q[1, 1] * Q[2, 2] - Q[1, 2] * Q[2, 1]) - Q[0, 1] * (Q[1, 0] * Q[2, 2] - Q[1, 2] * Q[2, 0])
           + Q[0, 2] * (Q[1, 0] * Q[2, 1] - Q[1, 1] * Q[2, 0]))  # fmt: skip
    d = 1.0 if det > 0 else -1.0
    for r in range(3):
        for c in range(3):
            R[r, c] = U[r, 0] * Vt[0, c] + U[r, 1] * Vt[1, c] + d * U[r, 2] * Vt[2, c]
    n[0], n[1], n[2] = n0, n1, n2
    for r in range(3):
        t[r] = (H[r, 0] - R[r, 0]) * n0 + (H[r, 1] - R[r, 1]) * n1 + (H[r, 2] - R[r, 2]) * n2
    return True


@_jit
def _least_squares_qr(A: np.ndarray, b: np.ndarray, x: np.ndarray) -> bool:
    r"""``x = argmin ||A x - b||`` (``A`` (m, n), m >= n, ``b`` (m,), ``x`` (n,)) by Householder QR; ``A`` and ``b``
    are overwritten. False where a diagonal entry of ``R`` is below ``max(m, n) eps`` of the largest (numpy's
    ``lstsq`` cut-off: it then returns a minimum-norm solution, which is not this one).

    .. math:: \mathbf{A} = \mathbf{Q} \mathbf{R}, \qquad \mathbf{R} \mathbf{x} = (\mathbf{Q}^T \mathbf{b})_{1..n}
    """
    m, n = A.shape
    for j in range(n):
        tail = 0.0
        for i in range(j + 1, m):
            tail += A[i, j] * A[i, j]
        norm = math.sqrt(A[j, j] * A[j, j] + tail)
        if norm == 0.0:
            return False
        alpha = -norm if A[j, j] > 0 else norm
        v0 = A[j, j] - alpha
        vnorm2 = v0 * v0 + tail
        A[j, j] = v0  # the reflector v = (A[j, j] - alpha, A[j+1:, j]) kept in place below the diagonal
        if vnorm2 > 0.0:
            for c in range(j + 1, n):
                dot = 0.0
                for i in range(j, m):
                    dot += A[i, j] * A[i, c]
                f = 2.0 * dot / vnorm2
                for i in range(j, m):
                    A[i, c] -= f * A[i, j]
            dot = 0.0
            for i in range(j, m):
                dot += A[i, j] * b[i]
            f = 2.0 * dot / vnorm2
            for i in range(j, m):
                b[i] -= f * A[i, j]
        A[j, j] = alpha
    big = 0.0
    for j in range(n):
        big = max(big, abs(A[j, j]))
    for j in range(n):
        if not abs(A[j, j]) > max(m, n) * 2.220446049250313e-16 * big:
            return False
    for j in range(n - 1, -1, -1):
        acc = b[j]
        for c in range(j + 1, n):
            acc -= A[j, c] * x[c]
        x[j] = acc / A[j, j]
    return True


@_jit
def fit_motion_to_points(R: np.ndarray, t: np.ndarray, n: np.ndarray, m_star_h: np.ndarray, m: np.ndarray,
                         iterations: int) -> bool:  # fmt: skip
    r"""Gauss-Newton on ``(R, t)`` of ``H = R + t n^T`` (Eq. 7, ``n`` (3,) held) minimizing the transfer error of the
    points, in place (``R`` (3, 3), ``t`` (3,)): :func:`vsplan.control.servo25d.fit_motion_to_points`'s steps, its
    Jacobian, the least squares by Householder QR (:func:`_least_squares_qr`; the reference's ``numpy.linalg.lstsq``
    gives the same solution of a full-rank ``J``, to rounding), ``R <- exp([dw]_x) R``, ``t <- t + dt``.

    .. math:: \min_{\mathbf{R}, \mathbf{t}} \sum_j \left\lVert \pi\!\left((\mathbf{R} + \mathbf{t}\,
              \mathbf{n}^{T}) \mathbf{m}^*_j\right) - \mathbf{m}_j \right\rVert^2

    ``m_star_h`` (N, 3) homogeneous normalized desired points, ``m`` (N, 2) normalized current ones. False where a
    residual or a Jacobian entry is not finite or ``J`` is numerically rank-deficient (the reference decides there).
    """
    N = m.shape[0]
    J = np.empty((2 * N, 6))
    r = np.empty(2 * N)
    Rn = np.empty((3, 3))
    delta = np.empty(6)
    for _ in range(iterations):
        for j in range(N):
            x, y, w = m_star_h[j, 0], m_star_h[j, 1], m_star_h[j, 2]
            q0 = x * R[0, 0] + y * R[0, 1] + w * R[0, 2]
            q1 = x * R[1, 0] + y * R[1, 1] + w * R[1, 2]
            q2 = x * R[2, 0] + y * R[2, 1] + w * R[2, 2]
            nd = x * n[0] + y * n[1] + w * n[2]
            p0, p1, p2 = q0 + nd * t[0], q1 + nd * t[1], q2 + nd * t[2]
            iz = 1.0 / p2
            u, v = p0 * iz, p1 * iz
            r[2 * j], r[2 * j + 1] = -(u - m[j, 0]), -(v - m[j, 1])
            # rows of d p / d(delta_w, delta_t) = [-[R m*]x, (n^T m*) I]
            d0 = (0.0, q2, -q1, nd, 0.0, 0.0)
            d1 = (-q2, 0.0, q0, 0.0, nd, 0.0)
            d2 = (q1, -q0, 0.0, 0.0, 0.0, nd)
            for c in range(6):
                J[2 * j, c] = iz * (d0[c] - u * d2[c])
                J[2 * j + 1, c] = iz * (d1[c] - v * d2[c])
        for i in range(2 * N):
            if not math.isfinite(r[i]):
                return False
            for c in range(6):
                if not math.isfinite(J[i, c]):
                    return False
        if not _least_squares_qr(J, r, delta):
            return False
        _rotvec_to_matrix(delta[0], delta[1], delta[2], Rn)
        Rc = Rn @ R
        for i in range(3):
            for c in range(3):
                R[i, c] = Rc[i, c]
            t[i] = t[i] + delta[3 + i]
    return True


def warmup() -> float:
    """Compile (or load from the on-disk cache) every kernel of this module for the argument types the tracking
    law passes; returns the seconds it took (a sweep worker calls it before its first trial)."""
    import time

    t0 = time.perf_counter()
    x = np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]])
    s = 800.0 * x + 320.0
    L = np.empty((8, 6))
    P = np.empty((6, 8))
    interaction_matrix(x, np.ones(4), L)
    pinv_normal(L, P, np.zeros(6))
    w = np.array([0.0, 0.0, 1.0])
    for mode in (PLAN_DEPTHS, MODEL_DEPTHS, PLANE_DEPTHS):
        tracking_step(s, np.full(2, 320.0), np.full(2, 1.0 / 800.0), x.reshape(-1), P, np.zeros(6), np.zeros(6),
                      1.0, 0.5, 0.04, True, mode, x, x, np.eye(3), w, L, np.empty(26), np.zeros(6))  # fmt: skip
    observer_update(w, np.eye(3), x.reshape(-1), x.reshape(-1), np.zeros(6), 0.04, 1.5, 1e-6)
    model_log_depth_std(x, s, np.eye(3), 0.3, 1e-4)
    blk = pack_frame_rows(x.reshape(1, -1), P.reshape(1, 6, -1), np.zeros((1, 6)), x.reshape(1, 4, 2))[0]
    cst = pack_constants(np.full(2, 320.0), np.full(2, 1.0 / 800.0), x, np.eye(3), 0.04, 1.5, 1e-6)
    for mode in (PLAN_DEPTHS, MODEL_DEPTHS):
        tracking_frame(s, blk, cst, np.zeros(6), w, L, np.empty(26), 1.0, 0.5, 1.0, True, mode)
    observed_tracking_frame(s, blk, cst, np.zeros(6), w.copy(), np.eye(3), x.copy(), np.zeros(6), np.empty((4, 2)), L,
                            np.empty(26), 1.0, 0.5, 1.0, True, PLANE_DEPTHS, True)  # fmt: skip
    G, H = np.empty((3, 3)), np.empty((3, 3))
    homography_normalized(s, np.full(2, 320.0), np.full(2, 1.0 / 800.0), x, G)
    m_h = np.column_stack((x, np.ones(4)))
    scale_and_sign(np.eye(3), 1.0, m_h, H)
    for n in (1, 2, 4):  # cv2.decomposeHomographyMat's candidate counts
        R, t = np.eye(3), np.ones((3, 1))
        choose_candidate((R,) * n, (t,) * n, (t,) * n, m_h, w, np.empty(3))
    R, t, n = np.eye(3), np.zeros(3), np.empty(3)
    motion_with_known_normal(np.eye(3), w, R, t, n)
    fit_motion_to_points(R, t, n, m_h, x, 3)
    return time.perf_counter() - t0


# The compiled code reads only this module and the decorator's options (:mod:`vsplan._numba`).
_kernel_cache.key_cache_on_sources(sys.modules[__name__], [])
