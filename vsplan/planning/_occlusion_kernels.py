r"""Compiled (numba) kernels of the occlusion potential: ``V_o``'s distances, its force ``F_o`` and its step rule.

A loop-level transcription of the readable reference :class:`vsplan.planning.occlusion.OcclusionPotential`
(numpy, ``cv2.convexHull``), called by the path generator's kernel (:func:`vsplan.planning._kernels.
generate_path`) and by the global planner's state check (:mod:`vsplan.planning._search_kernels`):

* :func:`hull`: the silhouette, the convex hull of the projected vertices (Andrew's monotone chain,
  counter-clockwise in (u, v) as the reference's);
* :func:`pair_distances`: per mark and occluder the signed distance ``d_jo`` (px) to the silhouette, the unit
  normal and the nearest edge ``(ia, ib, t)`` (:func:`~vsplan.planning.occlusion.points_polygon`), ``+inf`` for
  an inactive pair and the bounding-box lower bound beyond ``clearance + margin``, as
  :meth:`~vsplan.planning.occlusion.OcclusionPotential.distances`;
* :func:`occlusion_force`: ``F_o = -b_o sum phi_m'(d_jo - c) (n^T ds_j/dUpsilon - sum_v w_v n^T dq_v/dUpsilon)^T``
  (:meth:`~vsplan.planning.occlusion.OcclusionPotential.force`, ``dq_v/dUpsilon`` of Eq. (4) times
  ``M_Upsilon``);
* :func:`step_safe`: :meth:`~vsplan.planning.occlusion.OcclusionPotential.step_safe`.

The occluders are stacked: ``X`` (V, 3) holds every vertex (goal frame, the planner's translation units),
occluder ``o`` being rows ``starts[o]:starts[o + 1]``. ``tests/test_planning_occlusion.py`` holds these equal to
the reference. This module imports numba, and neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from vsplan import _numba as _kernel_cache
from vsplan.planning import occlusion

_jit = _kernel_cache.kernel_jit
Z_NEAR = occlusion.Z_NEAR


@_jit
def hull(q: np.ndarray, n: int, idx: np.ndarray) -> int:
    """Convex hull (counter-clockwise in (u, v), Andrew's monotone chain) of ``q[:n]``; its size, indices in
    ``idx``."""
    order = np.arange(n)
    for i in range(1, n):  # insertion sort by (u, v): n <= 8 vertices
        c = order[i]
        k = i - 1
        while k >= 0 and (q[order[k], 0] > q[c, 0] or (q[order[k], 0] == q[c, 0] and q[order[k], 1] > q[c, 1])):
            order[k + 1] = order[k]
            k -= 1
        order[k + 1] = c
    h = np.empty(2 * n, dtype=np.int64)
    k = 0
    for s in range(2):
        start = k
        for ii in range(n):
            i = order[ii] if s == 0 else order[n - 1 - ii]
            while k >= start + 2:
                a = h[k - 2]
                b = h[k - 1]
                cross = (q[b, 0] - q[a, 0]) * (q[i, 1] - q[a, 1]) - (q[b, 1] - q[a, 1]) * (q[i, 0] - q[a, 0])
                if cross > 0:
                    break
                k -= 1
            h[k] = i
            k += 1
        k -= 1
    m = max(k, 1)
    for i in range(m):
        idx[i] = h[i]
    return m


@_jit
def _nearest_edge(su: float, sv: float, q: np.ndarray, idx: np.ndarray, m: int, out: np.ndarray) -> tuple[int, int]:
    """Signed distance of ``(su, sv)`` to the polygon ``q[idx[:m]]`` (CCW) and its derivative.

    ``out`` (4,) receives ``(distance, n_u, n_v, t)``; returns the nearest edge's ends ``(ia, ib)`` (indices
    into ``q``): :func:`vsplan.planning.occlusion.points_polygon` for one point.
    """
    best = math.inf
    inside = m >= 3
    ka = 0
    kb = 0
    bt = 0.0
    bx = 0.0
    by = 0.0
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
        d = math.hypot(dx, dy)
        if d < best:
            best, ka, kb, bt, bx, by = d, a, b, t, dx, dy
        if ex * ry - ey * rx < 0:
            inside = False
    sign = -1.0 if inside else 1.0
    out[0] = sign * best
    out[1] = sign * bx / best if best > 0 else 0.0
    out[2] = sign * by / best if best > 0 else 0.0
    out[3] = bt
    return ka, kb


@_jit
def pair_distances(fx: float, fy: float, u0: float, v0: float, ups: np.ndarray, R: np.ndarray, p: np.ndarray,
                   depth: np.ndarray, X: np.ndarray, starts: np.ndarray, reach: float, qv: np.ndarray,
                   zv: np.ndarray, D: np.ndarray, NT: np.ndarray, IE: np.ndarray) -> bool:  # fmt: skip
    """The pairs of :meth:`vsplan.planning.occlusion.OcclusionPotential.distances` at one pose, in place.

    ``p`` (N, 2), ``depth`` (N,) and ``R = gRc`` are the marks' planned image at ``ups``. Writes the projected
    vertices ``qv`` (V, 2) px and their depths ``zv`` (V,), and per mark ``j`` and occluder ``o``: ``D[j, o]``
    the signed distance (px; ``+inf`` inactive; the bounding-box lower bound where that is ``>= reach``, the
    clearance plus the margin), ``NT[j, o] = (n_u, n_v, t)`` and ``IE[j, o] = (ia, ib)`` of the nearest edge
    (zeros beyond ``reach``). Returns False if an active occluder straddles the camera plane (``D`` is then
    ``-inf`` everywhere).
    """
    n = p.shape[0]
    idx = np.empty(X.shape[0], dtype=np.int64)
    tmp = np.empty(4)
    for j in range(n):
        for o in range(starts.shape[0] - 1):
            D[j, o] = math.inf
            NT[j, o, 0] = 0.0
            NT[j, o, 1] = 0.0
            NT[j, o, 2] = 0.0
            IE[j, o, 0] = 0
            IE[j, o, 1] = 0
    for o in range(starts.shape[0] - 1):
        a = starts[o]
        nv = starts[o + 1] - a
        zmin = math.inf
        front = 0
        lo_u = math.inf
        lo_v = math.inf
        hi_u = -math.inf
        hi_v = -math.inf
        for v in range(a, a + nv):
            d0 = X[v, 0] - ups[0]
            d1 = X[v, 1] - ups[1]
            d2 = X[v, 2] - ups[2]
            cx = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
            cy = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
            cz = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
            qv[v, 0] = fx * cx / cz + u0
            qv[v, 1] = fy * cy / cz + v0
            zv[v] = cz
            zmin = min(zmin, cz)
            if cz > Z_NEAR:
                front += 1
            lo_u = min(lo_u, qv[v, 0])
            lo_v = min(lo_v, qv[v, 1])
            hi_u = max(hi_u, qv[v, 0])
            hi_v = max(hi_v, qv[v, 1])
        if front == 0:
            continue
        m = -1
        for j in range(n):
            if not zmin < depth[j]:
                continue
            if front < nv:
                for jj in range(n):
                    for oo in range(starts.shape[0] - 1):
                        D[jj, oo] = -math.inf
                return False
            ou = max(max(lo_u - p[j, 0], p[j, 0] - hi_u), 0.0)
            ov = max(max(lo_v - p[j, 1], p[j, 1] - hi_v), 0.0)
            box = math.hypot(ou, ov)
            if not box < reach:
                D[j, o] = box
                continue
            if m < 0:
                m = hull(qv[a : a + nv], nv, idx)
            ia, ib = _nearest_edge(p[j, 0], p[j, 1], qv[a : a + nv], idx, m, tmp)
            D[j, o] = tmp[0]
            NT[j, o, 0] = tmp[1]
            NT[j, o, 1] = tmp[2]
            NT[j, o, 2] = tmp[3]
            IE[j, o, 0] = a + ia
            IE[j, o, 1] = a + ib
    return True


@_jit
def _vertex_row_dot(nu: float, nv: float, fx: float, fy: float, u0: float, v0: float, qu: float, qv: float,
                    z: float, R: np.ndarray, Li: np.ndarray, out: np.ndarray) -> None:  # fmt: skip
    """``out = n^T dq_v/dUpsilon`` (6,): ``dq_v/dUpsilon = diag(f) L(q_v, Z_v) M_Upsilon`` (Eq. 4 with
    ``M_Upsilon = diag(gRc^T, Lw^-1)``, :meth:`~vsplan.planning.occlusion.OcclusionPotential.vertex_jacobian`)."""
    x = (qu - u0) / fx
    y = (qv - v0) / fy
    iz = 1.0 / z
    # n^T diag(f) L: the two rows of Eq. (4) weighted by n_u fx and n_v fy.
    a = nu * fx
    b = nv * fy
    l0 = -a * iz
    l1 = -b * iz
    l2 = (a * x + b * y) * iz
    l3 = a * x * y + b * (1.0 + y * y)
    l4 = -a * (1.0 + x * x) - b * x * y
    l5 = a * y - b * x
    for c in range(3):
        out[c] = l0 * R[c, 0] + l1 * R[c, 1] + l2 * R[c, 2]
        out[3 + c] = l3 * Li[0, c] + l4 * Li[1, c] + l5 * Li[2, c]


@_jit
def occlusion_force(fx: float, fy: float, u0: float, v0: float, R: np.ndarray, Li: np.ndarray, J: np.ndarray,
                    qv: np.ndarray, zv: np.ndarray, D: np.ndarray, NT: np.ndarray, IE: np.ndarray, clearance: float,
                    margin: float, gain: float, out: np.ndarray) -> bool:  # fmt: skip
    r"""``F_o = -(dV_o/dUpsilon)^T`` (6,) into ``out`` from the pairs of :func:`pair_distances`; whether non-zero.

    .. math:: F_o = -b_o \sum_{d_{jo} - c < m} \phi_m'(d_{jo} - c) \Big( n^T \frac{\partial s_j}{\partial \Upsilon}
              - (1 - t)\, n^T \frac{\partial q_{ia}}{\partial \Upsilon} - t\, n^T \frac{\partial q_{ib}}
              {\partial \Upsilon} \Big)^T

    ``J`` (2N, 6) is the marks' ``ds/dUpsilon``, ``Li = Lw^-1`` (3, 3), ``R = gRc``.
    """
    for c in range(6):
        out[c] = 0.0
    rowa = np.empty(6)
    rowb = np.empty(6)
    nonzero = False
    for j in range(D.shape[0]):
        for o in range(D.shape[1]):
            gap = D[j, o] - clearance
            if not gap < margin:
                continue
            x = gap / margin
            dphi = -((1.0 - x) * (1.0 - x)) / gap
            nu = NT[j, o, 0]
            nv = NT[j, o, 1]
            t = NT[j, o, 2]
            ia = IE[j, o, 0]
            ib = IE[j, o, 1]
            _vertex_row_dot(nu, nv, fx, fy, u0, v0, qv[ia, 0], qv[ia, 1], zv[ia], R, Li, rowa)
            _vertex_row_dot(nu, nv, fx, fy, u0, v0, qv[ib, 0], qv[ib, 1], zv[ib], R, Li, rowb)
            for c in range(6):
                g = nu * J[2 * j, c] + nv * J[2 * j + 1, c] - (1.0 - t) * rowa[c] - t * rowb[c]
                out[c] -= gain * dphi * g
            nonzero = True
    if nonzero:
        nonzero = False
        for c in range(6):
            if out[c] != 0.0:
                nonzero = True
    return nonzero


@_jit
def min_distance(D: np.ndarray) -> float:
    """Smallest signed distance (px) in ``D`` (:meth:`~vsplan.planning.occlusion.OcclusionPotential.min_distance`)."""
    best = math.inf
    for j in range(D.shape[0]):
        for o in range(D.shape[1]):
            best = min(best, D[j, o])
    return best


@_jit
def step_safe(D: np.ndarray, D_new: np.ndarray, clearance: float, margin: float, fraction: float) -> bool:
    """:meth:`vsplan.planning.occlusion.OcclusionPotential.step_safe` from the pairs at the current pose (``D``)
    and at the candidate (``D_new``): every gap ``min(d - c, m)`` at the candidate positive and none shrinking by
    more than ``fraction`` of its current value."""
    for j in range(D.shape[0]):
        for o in range(D.shape[1]):
            if min(D_new[j, o] - clearance, margin) <= 0:
                return False
    for j in range(D.shape[0]):
        for o in range(D.shape[1]):
            g = min(D[j, o] - clearance, margin)
            g_new = min(D_new[j, o] - clearance, margin)
            if math.isfinite(g) and math.isfinite(g_new) and not g - g_new <= fraction * g:
                return False
    return True


# The compiled code reads Z_NEAR of ``occlusion``: key its on-disk cache on that source (:mod:`vsplan._numba`).
_kernel_cache.key_cache_on_sources(sys.modules[__name__], [occlusion])
