r"""The occlusion potential: keep every mark's image out of each occluder's projected silhouette.

Neither the paper nor its sequels plan around an object that hides the target. This module adds one more
potential to Eq. (1): an occluder is a convex body (a box, or a plate: a box of zero thickness) whose vertices
``X_v`` are known in the planner's goal frame, **in the planner's translation units** -- metres for the
known-target planner (sec. 2; the occluder's pose in the target frame is known, so
``gX_v = gMo oX_v``), ``d*`` for the planar planner (sec. 3; the occluder is given in the goal camera frame and
scaled like the translation, ``gX_v / d*``, so the planar planner needs only ``t / d*``). At the planned pose
``Upsilon = [gtc, u theta]`` its vertices project to

.. math::

    {}^c X_v = {}^g R_c^T ({}^g X_v - {}^g t_c), \qquad q_v = A \, {}^c X_v / Z_v ,

and its **silhouette** ``P_o`` is the convex hull of the ``q_v`` (a convex body projects to the convex hull of
its projected vertices). With ``d_jo`` the signed distance (px, positive outside) of mark ``j``'s image
``s_j`` to ``P_o``, the potential is

.. math::

    V_o(\Upsilon) = b_o \sum_{j, o \text{ active}} \phi_m(d_{jo} - c), \qquad
    \phi_m(d) = -\ln x + (x - 1) - \tfrac12 (x - 1)^2, \ x = d / m < 1; \quad \phi_m(d) = 0, \ d \ge m

(``c`` the clearance in px, the marks' image radius, so that a disk never touches the silhouette; ``m``
the margin in px: the log barrier of Eq. (3) minus its first two Taylor terms at ``d = m``, so
``phi = phi' = phi'' = 0`` at the margin and ``phi -> +inf`` as the gap ``d - c`` closes). A pair ``(j, o)`` is
active when some vertex of ``o`` is nearer the camera than mark ``j`` (``min_v Z_v < Z_j``; an occluder behind
the mark cannot hide it), and an occluder entirely behind the camera is inactive. An active occluder with
vertices on both sides of the camera plane has an unbounded silhouette: the pose is refused
(:meth:`OcclusionPotential.step_safe` is false, the potential is ``+inf``).

Its force is mapped to the planner's variables like the field-of-view barrier's (sec. 2, Eq. (4), (9)-(10)):

.. math::

    F_o = -\Big(\frac{\partial V_o}{\partial \Upsilon}\Big)^T
        = -b_o \sum \phi_m'(d_{jo} - c) \Big( n^T \frac{\partial s_j}{\partial \Upsilon}
          - \sum_{v \in e} w_v\, n^T \frac{\partial q_v}{\partial \Upsilon} \Big)^T ,

with ``n`` the unit vector from the nearest point of ``P_o``'s boundary to ``s_j`` (signed: outward),
``e`` the nearest edge (or vertex) of the hull and ``w_v`` the barycentric weights of the nearest point on it,
``ds_j/dUpsilon`` from the planner's model (``L M_Upsilon``) and ``dq_v/dUpsilon = diag(f) L(q_v, Z_v)
M_Upsilon`` with ``M_Upsilon = diag(gRc^T, Lw^-1)`` (Eq. 4; in ``d*`` units this is Eq. (9)-(10), where ``d*``
cancels). The distance to a convex set is C1 outside it, so ``F_o`` is continuous along a path that keeps the
marks outside; ``tests/test_planning_occlusion.py`` checks it against central differences of ``V_o`` on random
poses with both planners' models. This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.camera import interaction_matrix
from vsplan.errors import InvalidInputError
from vsplan.geometry import Lw_inverse, make_pose, matrix_to_rotvec, rotvec_to_matrix

#: Nearest camera depth (in the planner's translation units) of an occluder vertex that still projects; an
#: active occluder with a vertex nearer than this makes the pose unsafe.
Z_NEAR = 1e-3


def default_margin(width: int) -> float:
    """Occlusion margin (px) when none is given: 40 px per 640 px of image width.

    The influence distance beyond the clearance: it absorbs the tracking error (~12 px measured on the 20 %
    calibration case, docs/DESIGN.md) and deflects the path early enough: on configs/paper/fig5_occluder a
    20 px margin ends in a local minimum against the plate (``OCCLUDED``, the mark 43 px from it), 40 and
    80 px converge (measured).
    """
    return 40.0 * width / 640.0


def default_clearance(width: int) -> float:
    """Occlusion clearance (px) when none is given: 24 px per 640 px of image width.

    The barrier acts on the mark centres: the paper's disks (12 mm) are <= 24 px in radius at 640x480 at
    the cases' distances (docs/DESIGN.md), so a centre this far from a silhouette leaves its disk whole.
    """
    return 24.0 * width / 640.0


class OccludedGoalError(InvalidInputError):
    """A desired (or initial) mark lies inside, or within the margin of, an occluder's silhouette."""


class MarkModel(Protocol):
    """What the potential needs from a planner's image model (:class:`vsplan.planning.core.ImageModel`)."""

    def jacobian(self, upsilon: Array, p: Array, depth: Array, gRc: Array) -> Array: ...


def box_vertices(size: ArrayLike, pose: ArrayLike) -> Array:
    """Vertices (8, 3) of a box of ``size = (sx, sy, sz)`` centred at the origin of the 4x4 ``pose``.

    A plate is a box with ``sz = 0``; its 4 distinct corners are returned (shape (4, 3)).
    """
    size = np.asarray(size, dtype=float).reshape(3)
    if np.any(size < 0) or np.count_nonzero(size) < 2 or not np.all(np.isfinite(size)):
        raise InvalidInputError(f"occluder size must be >= 0 with at least two sides > 0, got {size.tolist()}")
    pose = np.asarray(pose, dtype=float)
    h = 0.5 * size
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    corners = np.unique(signs * h, axis=0)
    return corners @ pose[:3, :3].T + pose[:3, 3]


def occluder_pose(position: ArrayLike, rpy_deg: ArrayLike = (0.0, 0.0, 0.0)) -> Array:
    """Pose (4, 4) of an occluder from its centre (3,) m and roll-pitch-yaw (3,) deg: ``R = Rz Ry Rx``."""
    r, p, y = np.deg2rad(np.asarray(rpy_deg, dtype=float).reshape(3))
    R = rotvec_to_matrix([0, 0, y]) @ rotvec_to_matrix([0, p, 0]) @ rotvec_to_matrix([r, 0, 0])
    return make_pose(R, np.asarray(position, dtype=float).reshape(3))


def occlusion_margins(wMc: ArrayLike, K: ArrayLike, wP: ArrayLike, wX: list) -> Array:
    """Smallest signed distance (px) of the marks' true images to an occluder silhouette, per camera pose.

    Parameters
    ----------
    wMc : array_like, shape (F, 4, 4)
        Camera poses in the world (m).
    K : array_like, shape (3, 3)
        True intrinsics.
    wP : array_like, shape (N, 3)
        Mark centres in the world (m).
    wX : list of array_like, each (V, 3)
        Occluder vertices in the world (m).

    Returns
    -------
    ndarray, shape (F,)
        ``min_jo d_jo`` (the module's ``d``; ``+inf`` when no occluder can hide a mark): a mark centre is
        behind an occluder where it is <= 0, and its disk is partly hidden where it is below the disk's
        image radius.
    """
    pot = OcclusionPotential(list(wX), K, margin_px=1e9)  # every distance exact
    wP = np.asarray(wP, dtype=float)
    out = []
    for M in np.asarray(wMc, dtype=float).reshape(-1, 4, 4):
        ups = np.concatenate((M[:3, 3], matrix_to_rotvec(M[:3, :3])))
        cP = (wP - M[:3, 3]) @ M[:3, :3]
        p = cP[:, :2] / cP[:, 2:3] * np.diag(pot.K)[:2] + pot.K[:2, 2]
        out.append(pot.min_distance(ups, p, cP[:, 2]))
    return np.array(out)


def barrier_term(d: ArrayLike, margin: float) -> tuple[Array, Array]:
    """``phi_m(d)`` and ``phi_m'(d)`` of the module docstring, elementwise; ``+inf`` / ``-inf`` where ``d <= 0``.

    .. math:: \\phi_m(d) = -\\ln x + (x - 1) - \\tfrac12 (x - 1)^2,\\ x = d/m < 1, \\qquad
              \\phi_m'(d) = -(1 - x)^2 / d
    """
    d = np.asarray(d, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = d / margin
        inside = x < 1.0
        phi = np.where(inside, -np.log(x) + (x - 1.0) - 0.5 * (x - 1.0) ** 2, 0.0)
        dphi = np.where(inside, -((1.0 - x) ** 2) / d, 0.0)
    return np.where(d <= 0, np.inf, phi), np.where(d <= 0, -np.inf, dphi)


def convex_polygon(q: Array) -> Array:
    """Indices of the convex hull of the 2-D points ``q`` (V, 2), counter-clockwise in (u, v) pixel axes.

    ``cv2.convexHull`` picks the hull vertices; the geometry is then computed in double precision.
    """
    idx = cv2.convexHull(np.ascontiguousarray(q, dtype=np.float32), returnPoints=False).reshape(-1)
    poly = q[idx]
    area2 = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    return idx[::-1] if area2 < 0 else idx


@dataclass(frozen=True)
class PointPolygon:
    """Signed distance of a point to a convex polygon and where its nearest boundary point lies.

    Attributes
    ----------
    distance : float
        Signed distance (px): positive outside, negative inside.
    normal : ndarray, shape (2,)
        ``d distance / d s``: the unit vector from the nearest boundary point to ``s`` (outward when inside).
    vertices : tuple of int
        The one or two polygon vertices (indices into the projected vertices) spanning the nearest point.
    weights : tuple of float
        Their barycentric weights ``w_v`` (the nearest point is ``sum w_v q_v``).
    """

    distance: float
    normal: Array
    vertices: tuple[int, ...]
    weights: tuple[float, ...]


def points_polygon(S: Array, q: Array, hull: Array) -> tuple[Array, Array, Array, Array, Array]:
    """Signed distances of the points ``S`` (N, 2) to the convex polygon ``q[hull]`` (CCW) and their derivatives.

    Returns
    -------
    distance : ndarray, shape (N,)
        Signed distance (px): positive outside, negative inside.
    normal : ndarray, shape (N, 2)
        ``d distance / d s``: the unit vector from the nearest boundary point to ``s`` (sign included).
    ia, ib : ndarray of int, shape (N,)
        Indices (into ``q``) of the nearest edge's ends.
    t : ndarray, shape (N,)
        The nearest point is ``(1 - t) q_ia + t q_ib``; ``d distance / d q_ia = -(1 - t) normal`` and
        ``d distance / d q_ib = -t normal`` (the parameter's own derivative drops out: the normal is
        orthogonal to the edge, or ``t`` is clamped at a vertex).
    """
    A = q[hull]
    nxt = np.concatenate((hull[1:], hull[:1]))
    B = q[nxt]
    E = B - A  # (M, 2)
    ee = np.einsum("ij,ij->i", E, E)
    R0 = S[:, None, :] - A[None]  # (N, M, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        T = np.clip(np.where(ee > 0, np.einsum("nmk,mk->nm", R0, E) / ee, 0.0), 0.0, 1.0)
    Rv = R0 - T[..., None] * E[None]
    dist = np.hypot(Rv[..., 0], Rv[..., 1])
    k = np.argmin(dist, axis=1)
    n = np.arange(len(S))
    d = dist[n, k]
    cross = E[None, :, 0] * R0[..., 1] - E[None, :, 1] * R0[..., 0]
    inside = np.all(cross >= 0, axis=1) if len(hull) >= 3 else np.zeros(len(S), dtype=bool)
    sign = np.where(inside, -1.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        normal = np.where(d[:, None] > 0, sign[:, None] * Rv[n, k] / d[:, None], 0.0)
    return sign * d, normal, hull[k], nxt[k], T[n, k]


def point_polygon(s: Array, q: Array, hull: Array) -> PointPolygon:
    """:func:`points_polygon` for one point ``s`` (2,)."""
    d, nrm, ia, ib, t = points_polygon(np.asarray(s, dtype=float).reshape(1, 2), q, hull)
    return PointPolygon(float(d[0]), nrm[0], (int(ia[0]), int(ib[0])), (1.0 - float(t[0]), float(t[0])))


@dataclass
class OcclusionPotential:
    """``V_o`` and ``F_o`` of the module docstring for a set of convex occluders.

    Parameters
    ----------
    occluders : list of array_like, each (V, 3)
        Vertices of each occluder in the goal camera frame, in the planner's translation units (m for the
        known-target planner, ``d*`` for the planar one).
    K : array_like, shape (3, 3)
        Intrinsics the planner uses.
    margin_px : float
        Margin ``m`` (px): the barrier acts on marks whose gap ``d - c`` to a silhouette is below it (it
        absorbs the tracking error).
    gain : float
        ``b_o``.
    clearance_px : float
        ``c`` (px): the barrier is singular at ``d = c``, not ``0``; it acts on the mark centres, so ``c`` is
        the marks' image radius (a disk whose centre is ``c`` outside the silhouette is not clipped). The
        potential is then ``phi_m(d - c)``.
    """

    occluders: list
    K: ArrayLike
    margin_px: float = 40.0
    gain: float = 1.0
    clearance_px: float = 0.0
    _X: list = field(init=False, repr=False)
    _memo: list = field(init=False, repr=False, default_factory=list)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=float)
        if not (np.isfinite(self.margin_px) and self.margin_px > 0):
            raise InvalidInputError(f"occlusion margin_px must be > 0, got {self.margin_px}")
        if not (np.isfinite(self.gain) and self.gain >= 0):
            raise InvalidInputError(f"occlusion gain must be >= 0, got {self.gain}")
        if not (np.isfinite(self.clearance_px) and self.clearance_px >= 0):
            raise InvalidInputError(f"occlusion clearance_px must be >= 0, got {self.clearance_px}")
        self._X = []
        for i, X in enumerate(self.occluders):
            X = np.asarray(X, dtype=float)
            if X.ndim != 2 or X.shape[1] != 3 or X.shape[0] < 2 or not np.all(np.isfinite(X)):
                raise InvalidInputError(f"occluder {i}: vertices must be a finite (V >= 2, 3) array, got {X.shape}")
            self._X.append(X)

    def __len__(self) -> int:
        return len(self._X)

    def kernel_data(self) -> tuple[Array, Array, float, float, float]:
        """``(X, starts, clearance, margin, gain)`` for the compiled kernels
        (:mod:`vsplan.planning._occlusion_kernels`): every vertex stacked (V, 3), occluder ``o`` being rows
        ``starts[o]:starts[o + 1]`` (int64, (O + 1,))."""
        X = np.ascontiguousarray(np.concatenate(self._X)) if self._X else np.zeros((0, 3))
        starts = np.concatenate(([0], np.cumsum([len(x) for x in self._X]))).astype(np.int64)
        return X, starts, float(self.clearance_px), float(self.margin_px), float(self.gain)

    # -- geometry -------------------------------------------------------------------------------------------
    def project(self, upsilon: Array) -> list[tuple[Array, Array]]:
        """Each occluder's projected vertices ``q_v`` (V, 2) px and depths ``Z_v`` (V,) at ``Upsilon``."""
        R = rotvec_to_matrix(upsilon[3:])
        fx, fy, u0, v0 = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        out = []
        for X in self._X:
            cX = (X - upsilon[:3]) @ R
            Z = cX[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                q = np.column_stack((fx * cX[:, 0] / Z + u0, fy * cX[:, 1] / Z + v0))
            out.append((q, Z))
        return out

    def silhouettes(self, upsilon: Array) -> list[Array | None]:
        """Each occluder's silhouette polygon (M, 2) px at ``Upsilon`` (CCW); ``None`` if not entirely in front."""
        out = []
        for q, Z in self.project(upsilon):
            out.append(q[convex_polygon(q)] if np.all(Z > Z_NEAR) else None)
        return out

    def _pairs(self, upsilon: Array, p: Array, depth: Array):
        """Per occluder that can hide a mark: ``(o, j, points_polygon(...), q, Z)`` with ``j`` the active marks.

        ``None`` if an active occluder straddles the camera plane. The last two results are memoized (the
        path generator asks for the force and the step rule at the same poses).
        """
        key = np.asarray(upsilon, dtype=float).tobytes() + np.asarray(p, dtype=float).tobytes()
        for k, v in self._memo:
            if k == key:
                return v
        v = self._compute_pairs(upsilon, p, depth)
        self._memo = [(key, v), *self._memo[:1]]
        return v

    def _compute_pairs(self, upsilon: Array, p: Array, depth: Array):
        pairs = []
        for o, (q, Z) in enumerate(self.project(upsilon)):
            if np.all(Z <= Z_NEAR):
                continue
            j = np.flatnonzero(float(Z.min()) < depth)
            if not len(j):
                continue
            if np.any(Z <= Z_NEAR):
                return None
            # Marks farther from the silhouette's bounding box than clearance + margin feel no force: their
            # distance is reported as that lower bound (the hull is computed only for the others).
            lo, hi = q.min(axis=0), q.max(axis=0)
            out = np.maximum(np.maximum(lo - p[j], p[j] - hi), 0.0)
            box = np.hypot(out[:, 0], out[:, 1])
            near = box < self.clearance_px + self.margin_px
            dist, normal = box.copy(), np.zeros((len(j), 2))
            ia, ib, t = np.zeros(len(j), dtype=int), np.zeros(len(j), dtype=int), np.zeros(len(j))
            if np.any(near):
                dn, nn, an, bn, tn = points_polygon(p[j[near]], q, convex_polygon(q))
                dist[near], normal[near], ia[near], ib[near], t[near] = dn, nn, an, bn, tn
            pairs.append((o, j, (dist, normal, ia, ib, t), q, Z))
        return pairs

    def distances(self, upsilon: Array, p: Array, depth: Array) -> Array:
        """Signed distances ``d_jo`` (N, O) px of the marks to the silhouettes; ``+inf`` for inactive pairs.

        Exact where ``d_jo < clearance + margin``; beyond, a lower bound >= ``clearance + margin`` (the
        distance to the silhouette's bounding box), which the potential, its force and the step rule do not
        distinguish.

        ``-inf`` everywhere if an active occluder straddles the camera plane.
        """
        D = np.full((len(p), len(self._X)), np.inf)
        pairs = self._pairs(upsilon, p, depth)
        if pairs is None:
            D[:] = -np.inf
            return D
        for o, j, pp, _, _ in pairs:
            D[j, o] = pp[0]
        return D

    def min_distance(self, upsilon: Array, p: Array, depth: Array) -> float:
        """Smallest signed distance (px) of a mark to a silhouette that could hide it (``+inf`` if none)."""
        return float(self.distances(upsilon, p, depth).min()) if self._X else float("inf")

    # -- potential and force --------------------------------------------------------------------------------
    def potential(self, upsilon: Array, p: Array, depth: Array) -> float:
        """``V_o(Upsilon)`` (unitless), given the marks' planned pixels ``p`` (N, 2) and depths (N,)."""
        D = self.distances(upsilon, p, depth)
        d = D[np.isfinite(D) | (D < 0)]
        if d.size == 0:
            return 0.0
        return self.gain * float(np.sum(barrier_term(d - self.clearance_px, self.margin_px)[0]))

    def vertex_jacobian(self, upsilon: Array, q: Array, Z: Array, gRc: Array) -> Array:
        """``dq_v/dUpsilon = diag(f) L(q_v, Z_v) M_Upsilon``, Eq. (4) with ``M_Upsilon = diag(gRc^T, Lw^-1)``.

        Shape (2V, 6), px per Upsilon unit (the same expression in metres and in ``d*`` units, Eq. 9-10).
        """
        x = np.column_stack(((q[:, 0] - self.K[0, 2]) / self.K[0, 0], (q[:, 1] - self.K[1, 2]) / self.K[1, 1]))
        L = interaction_matrix(x, Z)
        L[0::2] *= self.K[0, 0]
        L[1::2] *= self.K[1, 1]
        J = np.empty_like(L)
        J[:, :3] = L[:, :3] @ gRc.T
        J[:, 3:] = L[:, 3:] @ Lw_inverse(upsilon[3:])
        return J

    def force(self, model: MarkModel, upsilon: Array, p: Array, depth: Array, gRc: Array) -> Array:
        """``F_o = -(dV_o/dUpsilon)^T`` (6,), in the planner's force units (1 per Upsilon unit).

        Parameters
        ----------
        model : ImageModel
            The planner's model; its ``jacobian`` gives ``ds/dUpsilon`` of the marks (2N, 6).
        upsilon : ndarray, shape (6,)
        p, depth, gRc : ndarray
            ``model.features(upsilon)``: pixels (N, 2), depths (N,), rotation (3, 3).
        """
        upsilon = np.asarray(upsilon, dtype=float)
        pairs = self._pairs(upsilon, p, depth)
        if pairs is None:
            raise InvalidInputError("an occluder straddles the camera plane: its silhouette is unbounded")
        grad = np.zeros(6)
        Js = None
        for o, j, (dist, normal, ia, ib, t), q, Z in pairs:
            gap = dist - self.clearance_px
            near = gap < self.margin_px
            if not np.any(near):
                continue
            if np.any(gap <= 0):
                raise InvalidInputError(
                    f"mark {int(j[np.argmin(gap)])} is within {self.clearance_px:g} px of "
                    f"occluder {o}'s silhouette: V_o is infinite"
                )
            if Js is None:
                Js = model.jacobian(upsilon, p, depth, gRc).reshape(-1, 2, 6)
            Jq = self.vertex_jacobian(upsilon, q, Z, gRc).reshape(-1, 2, 6)
            dphi = barrier_term(gap[near], self.margin_px)[1]
            nrm, tt = normal[near], t[near]
            g = (np.einsum("nk,nkc->nc", nrm, Js[j[near]])
                 - (1.0 - tt)[:, None] * np.einsum("nk,nkc->nc", nrm, Jq[ia[near]])
                 - tt[:, None] * np.einsum("nk,nkc->nc", nrm, Jq[ib[near]]))  # fmt: skip
            grad += dphi @ g
        return -self.gain * grad

    def step_safe(
        self,
        upsilon: Array,
        p: Array,
        depth: Array,
        p_new: Array,
        depth_new: Array,
        upsilon_new: Array,
        fraction: float,
    ) -> bool:
        """Step rule: no active silhouette straddles the camera, every mark keeps a gap ``d - c > 0`` to every
        silhouette, and no gap (capped at the margin ``m``) shrinks by more than ``fraction`` of its current value in
        one step (the image-border rule of :class:`vsplan.planning.core.PlannerOptions`, applied to the
        silhouettes).
        """
        # Gaps are capped at the margin: beyond it :meth:`distances` may report the bounding-box lower bound
        # instead of the exact distance, and the switch between the two is not continuous.
        D_new = np.minimum(self.distances(upsilon_new, p_new, depth_new) - self.clearance_px, self.margin_px)
        if np.any(D_new <= 0):
            return False
        D = np.minimum(self.distances(upsilon, p, depth) - self.clearance_px, self.margin_px)
        both = np.isfinite(D) & np.isfinite(D_new)
        return bool(np.all(D[both] - D_new[both] <= fraction * D[both]))


def occlusion_potential(
    vertices: list,
    K: ArrayLike,
    width: int,
    margin_px: float | None = None,
    gain: float = 1.0,
    clearance_px: float | None = None,
) -> OcclusionPotential:
    """An :class:`OcclusionPotential` with ``margin_px`` / ``clearance_px`` defaulting to
    :func:`default_margin` / :func:`default_clearance` of the image ``width`` (px)."""
    return OcclusionPotential(
        list(vertices),
        K,
        margin_px=default_margin(width) if margin_px is None else float(margin_px),
        gain=gain,
        clearance_px=default_clearance(width) if clearance_px is None else float(clearance_px),
    )


def check_goal_visible(
    pot: OcclusionPotential,
    p: Array,
    depth: Array,
    name: str = "desired",
    required_px: float | None = None,
    upsilon: Array | None = None,
) -> None:
    """Raise :class:`OccludedGoalError` if a ``name`` mark is within ``required_px`` of an occluder's silhouette.

    ``required_px`` defaults to the clearance plus the margin: a desired mark within it puts the goal inside
    the barrier, so it is not a minimum of ``V_a + V_o`` (or the mark is hidden there) and no plan can reach
    it. The initial view is checked with ``required_px = clearance`` (a clipped mark: ``V_o`` is infinite
    there). ``upsilon``: the pose of ``p`` (default the goal, 0).
    """
    required = pot.clearance_px + pot.margin_px if required_px is None else float(required_px)
    D = pot.distances(np.zeros(6) if upsilon is None else np.asarray(upsilon, dtype=float), p, depth)
    j, o = np.unravel_index(int(np.argmin(D)), D.shape)
    if D[j, o] <= required:
        what = "hidden by" if D[j, o] <= 0 else f"within {required:g} px of"
        raise OccludedGoalError(
            f"{name} mark {j} is {what} occluder {o} (signed distance {D[j, o]:.1f} px): no path avoids it"
        )
