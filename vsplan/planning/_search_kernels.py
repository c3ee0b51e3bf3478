"""Compiled (numba) kernel of the global planner's state check (:mod:`vsplan.planning.global_search`).

:func:`state_margins` is a loop-level transcription of the readable reference
:meth:`vsplan.planning.global_search.Constraints.margins` (numpy, :class:`~vsplan.planning.occlusion.
OcclusionPotential`): the planned image of the marks (:func:`vsplan.planning._kernels.features`, sec. 2 or
Eq. 11), their smallest margin to the barrier's limits, the occluders' projected vertices and the smallest
signed distance (px) of an active mark to a silhouette, minus the clearance. The silhouette is the convex
hull of the projected vertices (:func:`vsplan.planning._occlusion_kernels.hull`, ``cv2.convexHull`` in the
reference); the distance is the nearest edge's, negative inside. ``tests/test_global_search.py`` holds the
two equal. This module imports numba, and neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from vsplan import _numba as _kernel_cache
from vsplan.planning import _kernels, _occlusion_kernels, occlusion
from vsplan.planning._kernels import features
from vsplan.planning._occlusion_kernels import hull as _hull

_jit = _kernel_cache.kernel_jit
Z_NEAR = occlusion.Z_NEAR


@_jit
def _signed_distance(su: float, sv: float, q: np.ndarray, idx: np.ndarray, m: int) -> float:
    """Signed distance (px) of ``(su, sv)`` to the convex polygon ``q[idx[:m]]`` (CCW): negative inside."""
    best = math.inf
    inside = m >= 3
    for e in range(m):
        a = idx[e]
        b = idx[(e + 1) % m]
        ex = q[b, 0] - q[a, 0]
        ey = q[b, 1] - q[a, 1]
        rx = su - q[a, 0]
        ry = sv - q[a, 1]
        ee = ex * ex + ey * ey
        t = 0.0
        if ee > 0:
            t = min(1.0, max(0.0, (rx * ex + ry * ey) / ee))
        dx = rx - t * ex
        dy = ry - t * ey
        best = min(best, math.sqrt(dx * dx + dy * dy))
        if ex * ry - ey * rx < 0:
            inside = False
    return -best if inside else best


@_jit
def state_margins(kind: int, pts: np.ndarray, nvec: np.ndarray, fx: float, fy: float, u0: float, v0: float,
                  u_m: float, u_M: float, v_m: float, v_M: float, ups: np.ndarray, X: np.ndarray, starts: np.ndarray,
                  clearance: float, p: np.ndarray, depth: np.ndarray, R: np.ndarray,
                  verts: np.ndarray) -> tuple[float, float]:  # fmt: skip
    """``(image margin, occlusion gap)`` (px) at ``ups``, and ``p`` (N, 2), ``depth`` (N,), ``gRc`` ``R``,
    the occluders' projected vertices ``verts`` (V, 2) in place (NaN for an occluder not entirely in front).

    ``X`` (V, 3) stacks the occluders' vertices (goal frame, the planner's translation units), occluder ``o``
    being rows ``starts[o]:starts[o + 1]``. A mark behind the camera gives ``-inf`` for both; an active
    occluder across the camera plane ``-inf`` gap; no active pair ``+inf``.
    """
    features(kind, pts, nvec, fx, fy, u0, v0, ups, p, depth, R)
    n = p.shape[0]
    m_img = math.inf
    for j in range(n):
        if not depth[j] > 0:
            return -math.inf, -math.inf
        uc = p[j, 0] - u0
        vc = p[j, 1] - v0
        m_img = min(m_img, min(min(uc - u_m, u_M - uc), min(vc - v_m, v_M - vc)))
    gap = math.inf
    idx = np.empty(X.shape[0], dtype=np.int64)
    for o in range(starts.shape[0] - 1):
        a = starts[o]
        nv = starts[o + 1] - a
        zmin = math.inf
        front = 0
        q = np.empty((nv, 2))
        for v in range(nv):
            d0 = X[a + v, 0] - ups[0]
            d1 = X[a + v, 1] - ups[1]
            d2 = X[a + v, 2] - ups[2]
            cx = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
            cy = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
            cz = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
            q[v, 0] = fx * cx / cz + u0
            q[v, 1] = fy * cy / cz + v0
            verts[a + v, 0] = q[v, 0]
            verts[a + v, 1] = q[v, 1]
            zmin = min(zmin, cz)
            if cz > Z_NEAR:
                front += 1
        if front < nv:  # the silhouette of an occluder not entirely in front is unbounded: no vertex motion
            for v in range(nv):
                verts[a + v, 0] = math.nan
                verts[a + v, 1] = math.nan
        if front == 0:
            continue
        m = -1
        for j in range(n):
            if not zmin < depth[j]:
                continue
            if front < nv:
                return m_img, -math.inf
            if m < 0:
                m = _hull(q, nv, idx)
            gap = min(gap, _signed_distance(p[j, 0], p[j, 1], q, idx, m) - clearance)
    return m_img, gap


@_jit
def _motion(p0: np.ndarray, p1: np.ndarray, v0: np.ndarray, v1: np.ndarray, res: float, res_v: float) -> float:
    """:func:`vsplan.planning.global_search._motion`: the largest mark motion over ``res``, or vertex motion
    (finite vertices only) over ``res_v``."""
    d = 0.0
    for j in range(p0.shape[0]):
        d = max(d, math.sqrt((p1[j, 0] - p0[j, 0]) ** 2 + (p1[j, 1] - p0[j, 1]) ** 2) / res)
    for v in range(v0.shape[0]):
        e = (v1[v, 0] - v0[v, 0]) ** 2 + (v1[v, 1] - v0[v, 1]) ** 2
        if math.isfinite(e):
            d = max(d, math.sqrt(e) / res_v)
    return d if math.isfinite(d) else math.inf


@_jit
def walk_edge(kind: int, pts: np.ndarray, nvec: np.ndarray, fx: float, fy: float, u0: float, v0: float,
              u_m: float, u_M: float, v_m: float, v_M: float, ua: np.ndarray, ub: np.ndarray, X: np.ndarray,
              starts: np.ndarray, clearance: float, res: float, res_v: float, image_req: float, occ_req: float,
              z_near: float, min_dl: float, out: np.ndarray) -> int:  # fmt: skip
    """:meth:`vsplan.planning.global_search.Constraints.edge` without joints: the checked poses of the edge
    ``ua -> ub`` (``ua`` excluded) in ``out`` (rows), their number, or -1 if the edge is invalid (a pose
    violates a margin, the step falls below ``min_dl``, or ``out`` is full)."""
    n = pts.shape[0]
    pa, da, Ra, va = np.empty((n, 2)), np.empty(n), np.empty((3, 3)), np.empty((X.shape[0], 2))
    pb, db, Rb, vb = np.empty((n, 2)), np.empty(n), np.empty((3, 3)), np.empty((X.shape[0], 2))
    u = np.empty(6)
    state_margins(kind, pts, nvec, fx, fy, u0, v0, u_m, u_M, v_m, v_M, ua, X, starts, clearance, pa, da, Ra, va)
    mi, mo = state_margins(kind, pts, nvec, fx, fy, u0, v0, u_m, u_M, v_m, v_M, ub, X, starts, clearance, pb, db,
                           Rb, vb)  # fmt: skip
    if not _valid(pb, db, mi, mo, image_req, occ_req, z_near):
        return -1
    m_end = _motion(pa, pb, va, vb, res, res_v)
    dl = min(1.0, 0.9 / max(m_end, 1e-12))
    lam = 0.0
    k = 0
    while lam < 1.0:
        dl = min(dl, 1.0 - lam)
        for i in range(6):
            u[i] = (1.0 - lam - dl) * ua[i] + (lam + dl) * ub[i]
        mi, mo = state_margins(kind, pts, nvec, fx, fy, u0, v0, u_m, u_M, v_m, v_M, u, X, starts, clearance, pb,
                               db, Rb, vb)  # fmt: skip
        m = _motion(pa, pb, va, vb, res, res_v)
        if m > 1.0:
            dl *= 0.5
            if dl < min_dl:
                return -1
            continue
        if not _valid(pb, db, mi, mo, image_req, occ_req, z_near) or k >= out.shape[0]:
            return -1
        out[k, :] = u
        k += 1
        pa[:, :] = pb
        va[:, :] = vb
        lam += dl
        dl *= min(2.0, 0.9 / max(m, 1e-12))
    return k


@_jit
def _valid(
    p: np.ndarray, depth: np.ndarray, m_img: float, m_occ: float, image_req: float, occ_req: float, z_near: float
) -> bool:
    """:meth:`vsplan.planning.global_search.Constraints.valid` without joints."""
    for j in range(p.shape[0]):
        if not (math.isfinite(p[j, 0]) and math.isfinite(p[j, 1]) and depth[j] > z_near):
            return False
    return m_img >= image_req and m_occ >= occ_req


@_jit
def sample_states(kind: int, pts: np.ndarray, nvec: np.ndarray, fx: float, fy: float, u0: float, v0: float,
                  U: np.ndarray, X: np.ndarray, starts: np.ndarray, reach: float, P: np.ndarray, DEP: np.ndarray,
                  RR: np.ndarray, OM: np.ndarray) -> None:  # fmt: skip
    """The planned image at each pose ``U[i]`` (S, 6): pixels ``P`` (S, N, 2), depths ``DEP`` (S, N), ``gRc``
    ``RR`` (S, 3, 3) and the smallest signed distance (px) of a mark to a silhouette ``OM`` (S,), in place
    (:func:`vsplan.planning._kernels.features`, :func:`vsplan.planning._occlusion_kernels.pair_distances`)."""
    n = pts.shape[0]
    n_occ = starts.shape[0] - 1
    qv, zv = np.empty((X.shape[0], 2)), np.empty(X.shape[0])
    D, NT, IE = np.empty((n, n_occ)), np.empty((n, n_occ, 3)), np.empty((n, n_occ, 2), np.int64)
    for i in range(U.shape[0]):
        features(kind, pts, nvec, fx, fy, u0, v0, U[i], P[i], DEP[i], RR[i])
        _occlusion_kernels.pair_distances(fx, fy, u0, v0, U[i], RR[i], P[i], DEP[i], X, starts, reach, qv, zv, D,
                                          NT, IE)  # fmt: skip
        OM[i] = _occlusion_kernels.min_distance(D)


# The compiled code inlines the path generator's features (and what they inline) and reads Z_NEAR: key its
# on-disk cache on those sources (:mod:`vsplan._numba`).
_kernel_cache.key_cache_on_sources(sys.modules[__name__], [_kernels, _occlusion_kernels, occlusion])
