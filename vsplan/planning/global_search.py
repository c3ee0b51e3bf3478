r"""A global, sampling-based planner in the camera's pose space, behind the potential field of Eq. (1).

The potential field (sec. 2-3) is a local method: an occluder, a joint limit or the barrier itself can stop it
in a local minimum short of the goal. This module searches the planner's own variables ``Upsilon = [gtc, u
theta]`` (sec. 2: ``gtc`` in metres, known target; sec. 3: ``gtc / d*``, planar target, so no ``d*`` is needed)
with a rapidly-exploring random tree grown from ``Upsilon_0`` and steered greedily to the goal
``Upsilon = 0`` (RRT with the CONNECT heuristic of RRT-Connect, LaValle & Kuffner 2000). Every state is
checked against what the field knows (:class:`Constraints`):

* every mark in front of the camera and its image at least ``image_margin`` px inside the barrier's limits
  (the image edges moved in by the marks' image radius, :class:`~vsplan.planning.potentials.ImageLimits`),
* every mark at least ``occlusion_margin`` px beyond the clearance from every occluder silhouette that can
  hide it (:class:`~vsplan.planning.occlusion.OcclusionPotential`), no active occluder across the camera plane,
* for an arm, every joint inside its limits on the joint path tracked along the edge
  (:meth:`~vsplan.planning.joint_limits.ArmPlanningModel.track`).

An edge (a straight segment in ``Upsilon``) is checked **densely**: at poses so close that no mark moves more
than ``check_px`` px in the image between two of them, and no vertex of an occluder in front of the camera
more than ``max(check_px, occlusion_margin / 2)``; since every checked pose keeps the image margin above
``check_px`` and the occlusion gap above the sum of the two motions, no mark can cross a border or a silhouette
in between (to first order).
The tree's path is shortened (random shortcuts), resampled so the fastest mark moves at most ``step_px`` px per
sample (the field's step policy), and refined by the field: from the earliest waypoint where Eq. (1) reaches
the goal, the field plans the rest (its barrier smooths the path and keeps the margins); before it the
resampled search path is used. Deterministic for a given ``numpy.random.Generator``. This module imports
neither PyBullet nor MCAP.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vsplan._types import Array
from vsplan.planning.core import ImageModel, PlannerOptions, border_clearance
from vsplan.planning.joint_limits import ArmPlanningModel
from vsplan.planning.occlusion import Z_NEAR, OcclusionPotential, check_goal_visible
from vsplan.planning.potentials import ImageLimits
from vsplan.planning.result import PlanStatus

#: Largest rotation angle (rad) a sample may have: the rotation vector ``u theta`` is used as a chart, which
#: is singular at ``theta = pi``.
MAX_ANGLE = 0.95 * math.pi
#: Fractions of the dense search path from which the field is tried, in this order (refinement): each field run
#: that stalls costs a full reference plan with the occluders, so only two.
FIELD_START_FRACTIONS = (0.5, 0.8)
#: An edge whose dense check needs a step of the path parameter below ``1 / MAX_EDGE_CHECKS**2`` is refused
#: (an image motion that does not vanish with the step: a mark crossing the camera plane).
MAX_EDGE_CHECKS = 4096


@dataclass(frozen=True)
class SearchOptions:
    """Settings of the global planner.

    Attributes
    ----------
    max_nodes : int
        Budget: the search gives up (``no_path_found``) after this many samples or tree nodes, whichever
        comes first.
    step : float
        Longest tree edge in normalized ``Upsilon`` units (translation divided by the mean desired depth,
        rotation in rad).
    check_px : float
        Dense edge check: largest image motion (px) of any mark or occluder vertex between two checked poses.
    image_margin_px, occlusion_margin_px : float
        Required margins (px) of every mark to the barrier's limits and beyond the clearance to a silhouette;
        each is capped at half the smaller of the initial and desired views' own margins.
    goal_bias : float
        Probability that a sample is the goal.
    spread : float
        Standard deviation (normalized units) of the samples around the straight path ``Upsilon_0 -> 0``.
    shortcuts : int
        Random shortcut attempts on the found path.
    """

    max_nodes: int = 3000
    step: float = 0.1
    check_px: float = 2.0
    image_margin_px: float = 10.0
    occlusion_margin_px: float = 10.0
    goal_bias: float = 0.2
    spread: float = 0.5
    shortcuts: int = 100

    def __post_init__(self) -> None:
        checks = {
            "max_nodes": self.max_nodes >= 1, "step": self.step > 0, "check_px": self.check_px > 0,
            "image_margin_px": self.image_margin_px >= 0, "occlusion_margin_px": self.occlusion_margin_px >= 0,
            "goal_bias": 0 <= self.goal_bias <= 1, "spread": self.spread > 0, "shortcuts": self.shortcuts >= 0,
        }  # fmt: skip
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or not np.isfinite(float(value)):
                raise ValueError(f"global planner option {name}={value!r} is out of range")


@dataclass
class State:
    """A checked pose: ``upsilon`` (6,), marks ``p`` (N, 2) px, ``depth`` (N,), ``gRc`` (3, 3), occluder
    vertices ``verts`` (M, 2) px (all occluders stacked; NaN for one not entirely in front), joints ``q`` (n,)
    or None, and the smallest image margin ``m_img`` and occlusion gap ``m_occ`` (px, :meth:`Constraints.margins`)."""

    upsilon: Array
    p: Array
    depth: Array
    gRc: Array
    verts: Array
    q: Array | None
    m_img: float = math.nan
    m_occ: float = math.nan


class Constraints:
    """Validity of poses and of straight edges between them (module docstring).

    Parameters
    ----------
    model : ImageModel
        The planner's image model (known or planar target).
    upsilon_init : ndarray, shape (6,)
    K : ndarray, shape (3, 3)
    image_size : (int, int)
    opts : PlannerOptions
        The field's options (alpha resolved); the barrier's limits and clearance come from them.
    search : SearchOptions
    occlusion : OcclusionPotential or None
    joints : ArmPlanningModel or None
    fast : bool
        Evaluate poses with the compiled :func:`vsplan.planning._search_kernels.state_margins` (default);
        ``False``: the numpy reference (:meth:`margins`), the same values to rounding.
    """

    def __init__(self, model: ImageModel, upsilon_init: Array, K: Array, image_size: tuple[int, int],
                 opts: PlannerOptions, search: SearchOptions, occlusion: OcclusionPotential | None,
                 joints: ArmPlanningModel | None, fast: bool = True) -> None:  # fmt: skip
        self.model, self.K, self.search = model, np.asarray(K, dtype=float), search
        self.occlusion = occlusion if occlusion is not None and len(occlusion) else None
        self.joints = joints
        if self.occlusion is not None:  # the field's refusals: a desired or initial mark at a silhouette
            check_goal_visible(self.occlusion, *model.features(np.zeros(6))[:2])
            check_goal_visible(self.occlusion, *model.features(upsilon_init)[:2], name="initial",
                               required_px=self.occlusion.clearance_px, upsilon=upsilon_init)  # fmt: skip
        clearance = border_clearance(model, upsilon_init, self.K, image_size, opts)
        self.lim = ImageLimits.from_intrinsics(self.K, image_size, opts.alpha, clearance)
        self._kernel = _kernel_args(model, self.K, self.lim, self.occlusion) if fast else None
        self.image_req = 0.0
        self.occ_req = 0.0
        ends = [self.evaluate(np.asarray(upsilon_init, dtype=float), None), self.evaluate(np.zeros(6), None)]
        self.image_req = min(search.image_margin_px, 0.5 * min(s.m_img for s in ends))
        self.occ_req = min(search.occlusion_margin_px, 0.5 * min(s.m_occ for s in ends))

    def evaluate(self, upsilon: Array, q_prev: Array | None) -> State:
        """The :class:`State` at ``upsilon`` (joints tracked from ``q_prev``; the initial joints if None)."""
        upsilon = np.asarray(upsilon, dtype=float)
        q = None
        if self.joints is not None:
            q = self.joints.track(upsilon, self.joints.q_init if q_prev is None else q_prev, iterations=3)
        if self._kernel is not None:
            sk, head, X, starts, clearance = self._kernel
            n = head[1].shape[0]
            p, depth, R, verts = np.empty((n, 2)), np.empty(n), np.empty((3, 3)), np.empty((X.shape[0], 2))
            m_img, m_occ = sk.state_margins(*head, upsilon, X, starts, clearance, p, depth, R, verts)
            return State(upsilon, p, depth, R, verts, q, m_img, m_occ)
        p, depth, gRc = self.model.features(upsilon)
        verts = np.zeros((0, 2))
        if self.occlusion is not None:
            proj = self.occlusion.project(upsilon)
            verts = np.concatenate([np.where(np.all(Z > Z_NEAR), v, np.nan) for v, Z in proj])
        s = State(upsilon, p, depth, gRc, verts, q)
        s.m_img, s.m_occ = self.margins(s)
        return s

    def margins(self, s: State) -> tuple[float, float]:
        """Smallest image margin (px, to the barrier's limits) and occlusion gap (px, beyond the clearance)
        of the pose ``s`` (numpy reference; ``-inf`` for a mark behind the camera)."""
        if np.any(s.depth <= 0):
            return -math.inf, -math.inf
        u0, v0 = self.K[0, 2], self.K[1, 2]
        m_img = float(self.lim.margin(s.p[:, 0] - u0, s.p[:, 1] - v0).min())
        m_occ = math.inf
        if self.occlusion is not None:
            m_occ = self.occlusion.min_distance(s.upsilon, s.p, s.depth) - self.occlusion.clearance_px
        return m_img, m_occ

    def _walk_compiled(self, a: State, b_upsilon: Array, res: float, res_v: float,
                       keep_all: bool) -> list[State] | None:  # fmt: skip
        """:meth:`edge` by the compiled walk (no joints)."""
        sk, head, X, starts, clearance = self._kernel
        out = np.empty((MAX_EDGE_CHECKS * 16, 6))
        k = sk.walk_edge(*head, a.upsilon, b_upsilon, X, starts, clearance, res, res_v, self.image_req,
                         self.occ_req, Z_NEAR, 1.0 / MAX_EDGE_CHECKS**2, out)  # fmt: skip
        if k <= 0:
            return None
        rows = out[:k] if keep_all else out[k - 1 : k]
        states = [self.evaluate(u.copy(), None) for u in rows]
        states[-1] = self.evaluate(b_upsilon, None)  # the edge ends exactly on b
        return states

    def valid(self, s: State) -> bool:
        """Whether the pose keeps every margin (marks in front, inside, off the occluders, joints inside)."""
        if not np.all(np.isfinite(s.p)) or np.any(s.depth <= Z_NEAR):
            return False
        if not (s.m_img >= self.image_req and s.m_occ >= self.occ_req):
            return False
        if self.joints is not None and not np.all(self.joints.potential.margins(s.q) > 0):
            return False
        return True

    def edge(
        self, a: State, b_upsilon: Array, resolution_px: float | None = None, keep_all: bool = False
    ) -> list[State] | None:
        """The checked poses of the straight edge ``a -> b_upsilon`` (excluding ``a``), or None if it is invalid.

        The edge is walked from ``a`` in steps of the path parameter adapted so that no mark moves more than
        ``resolution_px`` (default ``check_px``) between two consecutive poses, and no vertex of an occluder in
        front of the camera more than the larger of that and half the required occlusion gap (a step that
        moves one farther is halved; the next step is predicted from the last one's motion, aiming at 0.9 of
        the resolution); every pose must be :meth:`valid`. The joints are tracked pose after pose from
        ``a.q``; the last one must reach its pose (residual below 1e-6 m / rad). Without joints the walk is
        compiled (:func:`vsplan.planning._search_kernels.walk_edge`) and only the last pose is returned unless
        ``keep_all``.
        """
        res = self.search.check_px if resolution_px is None else float(resolution_px)
        res_v = max(res, 0.5 * self.occ_req)
        b_upsilon = np.asarray(b_upsilon, dtype=float)
        if self._kernel is not None and self.joints is None:
            return self._walk_compiled(a, b_upsilon, res, res_v, keep_all)
        end = self.evaluate(b_upsilon, a.q)
        if not self.valid(end):
            return None
        out, prev, lam = [], a, 0.0
        dl = min(1.0, 0.9 / max(_motion(a, end, res, res_v), 1e-12))
        while lam < 1.0:
            dl = min(dl, 1.0 - lam)
            s = self.evaluate((1.0 - lam - dl) * a.upsilon + (lam + dl) * b_upsilon, prev.q)
            m = _motion(prev, s, res, res_v)
            if m > 1.0:
                dl *= 0.5
                if dl < 1.0 / MAX_EDGE_CHECKS**2:
                    return None
                continue
            if not self.valid(s):
                return None
            out.append(s)
            prev, lam = s, lam + dl
            dl *= min(2.0, 0.9 / max(m, 1e-12))
        if self.joints is not None and self.joints.residual(out[-1].upsilon, out[-1].q) > 1e-6:
            return None
        return out


def _kernel_args(model: ImageModel, K: Array, lim: ImageLimits, occlusion: OcclusionPotential | None) -> tuple:
    """The kernel module and the arguments of :func:`vsplan.planning._search_kernels.state_margins` fixed for a
    plan: the model's kernel data, intrinsics and limits; the occluders' stacked vertices, their row starts and
    the clearance."""
    from vsplan.planning import _search_kernels  # numba, imported on the first search

    kind, pts, nvec, _ = model.kernel_data()
    head = (kind, pts, nvec, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), lim.u_m, lim.u_M,
            lim.v_m, lim.v_M)  # fmt: skip
    if occlusion is None:
        return _search_kernels, head, np.zeros((0, 3)), np.zeros(1, dtype=np.int64), 0.0
    X, starts, clearance, _, _ = occlusion.kernel_data()
    return _search_kernels, head, X, starts, clearance


def _motion(a: State, b: State, res: float, res_v: float) -> float:
    """Largest image motion from ``a`` to ``b`` of a mark (in units of ``res`` px) or of a vertex of an occluder
    entirely in front of the camera at both poses (in units of ``res_v`` px)."""
    d = math.sqrt(float(np.max(np.sum((b.p - a.p) ** 2, axis=1)))) / res
    if len(a.verts):
        dv = np.sum((b.verts - a.verts) ** 2, axis=1)
        dv = dv[np.isfinite(dv)]
        if len(dv):
            d = max(d, math.sqrt(float(dv.max())) / res_v)
    return d if np.isfinite(d) else math.inf


@dataclass
class SearchResult:
    """What :func:`search_path` found: ``waypoints`` (checked states, start to goal) or None, and its cost."""

    waypoints: list[State] | None
    nodes: int
    message: str


def search_path(cons: Constraints, upsilon_init: Array, rng: np.random.Generator) -> SearchResult:
    """Grow a tree from ``upsilon_init`` until a checked edge reaches ``Upsilon = 0`` (module docstring).

    Samples: the goal with probability ``goal_bias``, else a point of the straight path ``Upsilon_0 -> 0`` at a
    uniform fraction plus Gaussian noise of ``spread`` (normalized units: translation over the mean desired
    depth, rotation in rad; angles above :data:`MAX_ANGLE` redrawn). The nearest node (normalized Euclidean
    distance) is extended towards the sample by edges of at most ``step`` until an edge fails or the sample is
    reached (CONNECT); a node within ``step`` of the goal tries the edge to it.
    """
    opt = cons.search
    ups0 = np.asarray(upsilon_init, dtype=float)
    depth0 = cons.evaluate(np.zeros(6), None).depth
    scale = np.array([float(np.mean(depth0))] * 3 + [1.0] * 3)
    x0 = ups0 / scale
    root = cons.evaluate(ups0, None)
    if not cons.valid(root):
        return SearchResult(None, 0, "the initial pose violates a constraint")
    nodes, parent, X = [root], [-1], [x0]
    goal = np.zeros(6)
    for _ in range(opt.max_nodes):
        target = goal if rng.random() < opt.goal_bias else _sample(x0, opt.spread, rng)
        i = int(np.argmin(np.linalg.norm(np.asarray(X) - target, axis=1)))
        while len(nodes) <= opt.max_nodes:
            d = target - X[i]
            dn = float(np.linalg.norm(d))
            if dn < 1e-12:
                break
            x_new = X[i] + d * min(1.0, opt.step / dn)
            piece = cons.edge(nodes[i], x_new * scale)
            if piece is None:
                break
            nodes.append(piece[-1])
            parent.append(i)
            X.append(x_new)
            i = len(nodes) - 1
            if np.linalg.norm(x_new) <= opt.step:
                last = cons.edge(nodes[i], goal) if np.linalg.norm(x_new) > 0 else [nodes[i]]
                if last is not None:
                    chain = [last[-1]]
                    while i >= 0:
                        chain.append(nodes[i])
                        i = parent[i]
                    return SearchResult(chain[::-1], len(nodes), f"path found with {len(nodes)} tree nodes")
            if dn <= opt.step:
                break
        if len(nodes) > opt.max_nodes:
            break
    return SearchResult(None, len(nodes), f"no path within the budget of {opt.max_nodes} samples and tree nodes "
                                          f"({len(nodes)} nodes grown)")  # fmt: skip


def _sample(x0: Array, spread: float, rng: np.random.Generator) -> Array:
    """A sample near the straight path ``x0 -> 0`` (normalized units), rotation angle below :data:`MAX_ANGLE`."""
    while True:
        x = rng.random() * x0 + spread * rng.standard_normal(6)
        if np.linalg.norm(x[3:]) < MAX_ANGLE:
            return x


def shortcut(cons: Constraints, path: list[State], tries: int, rng: np.random.Generator) -> list[State]:
    """Random shortcuts of a checked path: ``tries`` times, two waypoints ``i < j - 1`` joined by a checked
    edge replace the waypoints between them. The joints along a shortcut are tracked from waypoint ``i``."""
    path = list(path)
    for _ in range(tries):
        if len(path) < 3:
            break
        i, j = sorted(rng.choice(len(path), size=2, replace=False))
        if j - i < 2:
            continue
        piece = cons.edge(path[i], path[j].upsilon)
        if piece is not None:
            path = [*path[: i + 1], piece[-1], *path[j + 1 :]]
    return path


def resample(cons: Constraints, path: list[State], step_px: float) -> tuple[list[State], list[int]] | None:
    """The path's poses with the fastest mark moving at most ``step_px`` px between samples, re-checked from
    the start (joints tracked sample after sample), and the waypoints' indices among them; None if a
    re-checked edge fails."""
    out, where = [path[0]], [0]
    for w in path[1:]:
        piece = cons.edge(out[-1], w.upsilon, resolution_px=step_px, keep_all=True)
        if piece is None:
            return None
        out.extend(piece)
        where.append(len(out) - 1)
    return out, where


FieldPlanner = Callable[[Array, ArmPlanningModel | None], dict]


def refine_with_field(cons: Constraints, dense: list[State], where: list[int], field: FieldPlanner,
                      opts: PlannerOptions) -> tuple[dict, int | None]:  # fmt: skip
    """The global path refined by the field: the dense search path up to the earliest candidate sample from
    which ``field(upsilon, joints)`` converges, then the field's path.

    The candidates are the samples at :data:`FIELD_START_FRACTIONS` of the dense path (``where``, the
    waypoints' indices into ``dense``, is not used for that). Returns the path
    dictionary of :func:`vsplan.planning.core.generate_path` (status ``CONVERGED``) and the dense index the
    field started from (None: the whole dense search path is used).
    """
    n = len(dense) - 1
    for k in sorted({round(f * n) for f in FIELD_START_FRACTIONS} - {0, n}):
        joints = None
        if cons.joints is not None:
            joints = copy.copy(cons.joints)
            joints.q_init = np.array(dense[k].q, dtype=float)
        tail = field(dense[k].upsilon, joints)
        if tail["status"] == PlanStatus.CONVERGED:
            return concatenate(states_path(cons, dense[: k + 1], opts), tail), k
    return states_path(cons, dense, opts), None


def states_path(cons: Constraints, dense: list[State], opts: PlannerOptions) -> dict:
    """A path dictionary (:func:`vsplan.planning.core.generate_path`'s keys) of checked states.

    The search path is not driven by forces: ``force_attractive`` / ``force_repulsive`` (and the occlusion
    and joint-limit forces) are recorded as zeros along it.
    """
    U = np.array([s.upsilon for s in dense])
    P = np.array([s.p for s in dense])
    u0, v0 = cons.K[0, 2], cons.K[1, 2]
    out = {
        "status": PlanStatus.CONVERGED, "message": "", "max_iterations": len(dense),
        "upsilon": U, "features": P, "depth": np.array([s.depth for s in dense]),
        "gRc": np.array([s.gRc for s in dense]), "force_attractive": np.zeros((len(U), 6)),
        "force_repulsive": np.zeros((len(U), 6)),
        "margin_px": cons.lim.margin(P[:, :, 0] - u0, P[:, :, 1] - v0).min(axis=1) + cons.lim.clearance,
        "step_length": np.concatenate(([0.0], np.linalg.norm(np.diff(U, axis=0), axis=1))),
    }  # fmt: skip
    if cons.occlusion is not None:
        out["force_occlusion"] = np.zeros((len(U), 6))
        out["occlusion_margin_px"] = _occlusion_margins(cons, dense, U)
    if cons.joints is not None:
        Q = np.array([s.q for s in dense])
        out.update({"joints": Q, "joint_margin": cons.joints.potential.margins(Q).min(axis=1),
                    "force_joint_limit": np.zeros((len(U), 6))})  # fmt: skip
    return out


def _occlusion_margins(cons: Constraints, dense: list[State], U: Array) -> Array:
    """Smallest signed distance (px) of a mark to a silhouette at each state: compiled
    (:func:`vsplan.planning._search_kernels.sample_states`) when the constraints are, else the reference."""
    occ = cons.occlusion
    if cons._kernel is None:
        return np.array([occ.min_distance(s.upsilon, s.p, s.depth) for s in dense])  # type: ignore[union-attr]
    sk, head, X, starts, clearance = cons._kernel
    n, npts = len(U), head[1].shape[0]
    P, D, R, om = np.empty((n, npts, 2)), np.empty((n, npts)), np.empty((n, 3, 3)), np.empty(n)
    sk.sample_states(*head[:7], np.ascontiguousarray(U), X, starts, clearance + occ.margin_px, P, D, R, om)  # type: ignore[union-attr]
    return om


def concatenate(head: dict, tail: dict) -> dict:
    """Two path dictionaries joined (``tail`` starts on ``head``'s last sample, which is kept once)."""
    out = dict(tail)
    for key, value in head.items():
        if isinstance(value, np.ndarray) and key in tail:
            out[key] = np.concatenate((value, tail[key][1:]))
    out["max_iterations"] = int(head["max_iterations"]) + int(tail["max_iterations"])
    return out
