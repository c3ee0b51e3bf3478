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

    V_o(\Upsilon) = b_o \sum_{j, o \text{ active}} \phi_m(d_{jo}), \qquad
    \phi_m(d) = -\ln x + (x - 1) - \tfrac12 (x - 1)^2, \ x = d / m < 1; \quad \phi_m(d) = 0, \ d \ge m

(``m`` the margin in px: the log barrier of Eq. (3) minus its first two Taylor terms at ``d = m``, so
``phi = phi' = phi'' = 0`` at the margin and ``phi -> +inf`` at the silhouette's edge). A pair ``(j, o)`` is
active when some vertex of ``o`` is nearer the camera than mark ``j`` (``min_v Z_v < Z_j``; an occluder behind
the mark cannot hide it), and an occluder entirely behind the camera is inactive. An active occluder with
vertices on both sides of the camera plane has an unbounded silhouette: the pose is refused
(:meth:`OcclusionPotential.step_safe` is false, the potential is ``+inf``).

Its force is mapped to the planner's variables like the field-of-view barrier's (sec. 2, Eq. (4), (9)-(10)):

.. math::

    F_o = -\Big(\frac{\partial V_o}{\partial \Upsilon}\Big)^T
        = -b_o \sum \phi_m'(d_{jo}) \Big( n^T \frac{\partial s_j}{\partial \Upsilon}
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
from vsplan.camera import InvalidInputError, interaction_matrix
from vsplan.geometry import Lw_inverse, rotvec_to_matrix

#: Nearest camera depth (in the planner's translation units) of an occluder vertex that still projects; an
#: active occluder with a vertex nearer than this makes the pose unsafe.
Z_NEAR = 1e-3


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


def point_polygon(s: Array, q: Array, hull: Array) -> PointPolygon:
    """Signed distance of ``s`` (2,) to the convex polygon ``q[hull]`` (CCW), with its derivative data.

    ``d distance / d q_v = -w_v normal`` for the vertices of the nearest edge (the nearest point's parameter
    drops out: the normal is orthogonal to the edge), which :meth:`OcclusionPotential.force` uses.
    """
    best = (np.inf, None, (), ())
    n = len(hull)
    inside = n >= 3
    for i in range(n):
        ia, ib = int(hull[i]), int(hull[(i + 1) % n]) if n > 1 else int(hull[i])
        a, b = q[ia], q[ib]
        e = b - a
        ee = float(e @ e)
        t = 0.0 if ee == 0.0 else min(1.0, max(0.0, float((s - a) @ e) / ee))
        c = a + t * e
        r = s - c
        dist = float(np.hypot(r[0], r[1]))
        if n >= 3 and e[0] * (s[1] - a[1]) - e[1] * (s[0] - a[0]) < 0:
            inside = False
        if dist < best[0]:
            verts, w = ((ia,), (1.0,)) if t in (0.0, 1.0) and ee > 0 else ((ia, ib), (1.0 - t, t))
            if t == 1.0:
                verts = (ib,)
            best = (dist, r, verts, w)
    dist, r, verts, w = best
    if dist == 0.0:
        return PointPolygon(0.0, np.zeros(2), verts, w)
    sign = -1.0 if inside else 1.0
    return PointPolygon(sign * dist, sign * r / dist, verts, w)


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
        Margin ``m`` (px): the barrier acts on marks closer than this to a silhouette. It acts on the mark
        centres, so it must exceed the marks' image radius plus the tracking error.
    gain : float
        ``b_o``.
    """

    occluders: list
    K: ArrayLike
    margin_px: float = 40.0
    gain: float = 1.0
    _X: list = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=float)
        if not (np.isfinite(self.margin_px) and self.margin_px > 0):
            raise InvalidInputError(f"occlusion margin_px must be > 0, got {self.margin_px}")
        if not (np.isfinite(self.gain) and self.gain >= 0):
            raise InvalidInputError(f"occlusion gain must be >= 0, got {self.gain}")
        self._X = []
        for i, X in enumerate(self.occluders):
            X = np.asarray(X, dtype=float)
            if X.ndim != 2 or X.shape[1] != 3 or X.shape[0] < 2 or not np.all(np.isfinite(X)):
                raise InvalidInputError(f"occluder {i}: vertices must be a finite (V >= 2, 3) array, got {X.shape}")
            self._X.append(X)

    def __len__(self) -> int:
        return len(self._X)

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
        """Active ``(j, o, PointPolygon, q, Z)``, or ``None`` if an active occluder straddles the camera plane."""
        pairs = []
        for o, (q, Z) in enumerate(self.project(upsilon)):
            if np.all(Z <= Z_NEAR):
                continue
            zmin = float(Z.min())
            active = [j for j in range(len(p)) if zmin < depth[j]]
            if not active:
                continue
            if np.any(Z <= Z_NEAR):
                return None
            hull = convex_polygon(q)
            for j in active:
                pairs.append((j, o, point_polygon(p[j], q, hull), q, Z))
        return pairs

    def distances(self, upsilon: Array, p: Array, depth: Array) -> Array:
        """Signed distances ``d_jo`` (N, O) px of the marks to the silhouettes; ``+inf`` for inactive pairs.

        ``-inf`` everywhere if an active occluder straddles the camera plane.
        """
        D = np.full((len(p), len(self._X)), np.inf)
        pairs = self._pairs(upsilon, p, depth)
        if pairs is None:
            D[:] = -np.inf
            return D
        for j, o, pp, _, _ in pairs:
            D[j, o] = pp.distance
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
        return self.gain * float(np.sum(barrier_term(d, self.margin_px)[0]))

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
        Jq: dict[int, Array] = {}
        for j, o, pp, q, Z in pairs:
            if pp.distance >= self.margin_px:
                continue
            if pp.distance <= 0:
                raise InvalidInputError(f"mark {j} is inside occluder {o}'s silhouette: V_o is infinite")
            if Js is None:
                Js = model.jacobian(upsilon, p, depth, gRc)
            if o not in Jq:
                Jq[o] = self.vertex_jacobian(upsilon, q, Z, gRc)
            dphi = float(barrier_term(pp.distance, self.margin_px)[1])
            g = pp.normal @ Js[2 * j : 2 * j + 2]
            for v, w in zip(pp.vertices, pp.weights, strict=True):
                g = g - w * (pp.normal @ Jq[o][2 * v : 2 * v + 2])
            grad += dphi * g
        return -self.gain * grad

    def step_safe(self, upsilon: Array, p: Array, depth: Array, p_new: Array, depth_new: Array, upsilon_new: Array,
                  fraction: float) -> bool:
        """Step rule: no active silhouette straddles the camera, every mark stays outside every silhouette, and
        no mark's distance to a silhouette shrinks by more than ``fraction`` of its current value in one step
        (the image-border rule of :class:`vsplan.planning.core.PlannerOptions`, applied to the silhouettes).
        """
        D_new = self.distances(upsilon_new, p_new, depth_new)
        if np.any(D_new <= 0):
            return False
        D = self.distances(upsilon, p, depth)
        both = np.isfinite(D) & np.isfinite(D_new)
        return bool(np.all(D[both] - D_new[both] <= fraction * D[both]))


def check_goal_visible(pot: OcclusionPotential, p_goal: Array, depth_goal: Array, name: str = "desired") -> None:
    """Raise :class:`OccludedGoalError` if a ``name`` mark is within the margin of an occluder at ``Upsilon = 0``.

    The goal is then not a minimum of ``V_a + V_o`` (or the mark is hidden there): no plan can reach it.
    """
    D = pot.distances(np.zeros(6), p_goal, depth_goal)
    j, o = np.unravel_index(int(np.argmin(D)), D.shape)
    if D[j, o] <= pot.margin_px:
        what = "hidden by" if D[j, o] <= 0 else f"within the {pot.margin_px:g} px margin of"
        raise OccludedGoalError(
            f"{name} mark {j} is {what} occluder {o} (signed distance {D[j, o]:.1f} px): no path avoids it"
        )
