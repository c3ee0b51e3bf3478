"""The potential-field path generator shared by both planners: Eq. (1) with an image-space step policy.

A planner supplies an :class:`ImageModel`: the planned image points ``s(Upsilon)`` (pixels) and their
Jacobian ``ds/dUpsilon`` (Eq. (4)/(9) times ``M_Upsilon``, sec. 2 / Eq. (10)). This module turns them into
the path ``Upsilon_0 .. Upsilon_K`` by

    Upsilon_{k+1} = Upsilon_k + eps_k F(Upsilon_k) / ||F(Upsilon_k)||        (Eq. 1, :func:`path_step`)

with ``F = F_a + F_r`` (Eq. 2, Eq. 3 and its smooth variant, :mod:`vsplan.planning.potentials`).

**Step policy** (:class:`PlannerOptions`): ``eps_k`` is chosen so that the fastest planned point moves by
``step_px`` pixels (first order, ``eps_k = step_px / max_j ||J_j F / ||F|| ||``), then halved until the step
is border-safe. A step so defined does not depend on the parameterization (``t`` in metres for sec. 2,
``t / d*`` for sec. 3), the target size or its distance: known-target and planar plans of one scene take
comparable numbers of steps (issue 10; a fixed length in Upsilon units took 1,600 vs 5,800-9,300 steps).
The iteration budget follows from the problem (:func:`iteration_budget`).

:func:`generate_path` is the readable reference; the planners run
:func:`vsplan.planning.fast.generate_path_fast` by default, a compiled transcription with the same contract
and the same path to rounding (``tests/test_planning_fast.py``). This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Protocol

import numpy as np

from vsplan._types import Array
from vsplan.errors import PointOutsideImageError
from vsplan.planning.joint_limits import ArmPlanningModel, joint_step_safe
from vsplan.planning.occlusion import OcclusionPotential, check_goal_visible
from vsplan.planning.potentials import (
    BARRIERS,
    Barrier,
    ImageLimits,
    attractive_force,
    influence_distances,
    mark_clearance_px,
    repulsive_gradient_s,
)
from vsplan.planning.result import PlanResult, PlanStatus

#: Without the barrier, a planned point farther than this many image diagonals from the principal point is
#: about to pass behind the camera (its image diverges as Z -> 0+): the plan ends ``DEGENERATE`` (the paper's
#: Figure 4c path reaches 0.7 diagonals).
FAR_DIAGONALS = 4.0


def default_alpha(width: int) -> float:
    """Barrier influence distance (px) when none is given: 50 px per 640 px of image width (Eq. 3).

    It is measured from the barrier's limits: the image edges, moved inwards by the marks' image radius when
    the plan is told their size (``mark_radius_m``, :func:`border_clearance`); for point features it acts on
    the centres and should exceed the marks' image radius (~20 px for the paper's disks at 640x480) plus the
    tracking error. Close to the goal it is limited by the desired margins
    (:func:`~vsplan.planning.potentials.influence_distances`), so the goal is never inside the barrier.
    """
    return 50.0 * width / 640.0


@dataclass(frozen=True)
class PlannerOptions:
    """Settings of the path generator: the single source of the planner's defaults.

    Attributes
    ----------
    alpha : float or None
        Influence distance of the image edges (px), Eq. (3); ``None``: :func:`default_alpha` of the image
        width (resolved by :meth:`for_image`).
        Each point's distance is further limited by its desired margin (``goal_fraction``).
    barrier : {"smooth", "paper"}
        ``"smooth"``: the C2 variant of Eq. (3) (:func:`~vsplan.planning.potentials.smooth_barrier_term`);
        ``"paper"``: Eq. (3) as printed, discontinuous at the edge of its set ``C`` (the path chatters there:
        step-by-step arc length 2.85x / 3.02x the arc sampled every 50 steps on the paper case).
    goal_fraction : float
        ``alpha_je = min(alpha, goal_fraction * d*_je)`` with ``d*_je`` the desired point's distance to each
        edge (:func:`~vsplan.planning.potentials.influence_distances`): the barrier vanishes at the goal.
    repulsion : bool
        Use the field-of-view barrier. ``False`` reproduces the paper's Figure 4c (the path is a straight
        line in Upsilon and points may leave the image; no border check is made; a point going behind the
        camera, or beyond :data:`FAR_DIAGONALS` image diagonals, ends the plan ``DEGENERATE``).
    a : float
        Attractive gain of Eq. (2).
    b : float
        Weight of the repulsive force (the paper uses 1).
    step_px : float
        Step policy: the image displacement (px) of the fastest planned point per step (first order).
    min_step_px : float
        The policy halves a step until it is border-safe; when the fastest point would move less than this
        (px), the plan fails with ``STEP_COLLAPSE``.
    displacement_fraction : float
        Step safety rule: no planned point may move by more than this fraction of its current distance to
        the image border in one step, and every point must stay strictly inside. Since a point moves along
        a nearly straight segment within a step, it can then never cross the border (docs/DESIGN.md, hazards).
    max_iterations : int or None
        Iteration cap (``ITERATION_CAP``); ``None``: :func:`iteration_budget`.
    budget_factor : float
        Multiple of the shortest plausible path in the derived budget (:func:`iteration_budget`).
    stall_window : int
        Local-minimum detector: over this many steps, ...
    stall_fraction : float
        ... the best distance to the goal ``||Upsilon||`` must improve by at least ``stall_fraction`` times the
        length travelled in Upsilon over the window, or the plan ends with ``LOCAL_MINIMUM``.
    mark_radius_m : float
        Radius (m) of the disk marks; the barrier's limits keep their image radius off the border
        (:func:`border_clearance`). 0 (the default): point features, the limits are the image edges. Not a
        config key: it is what the system knows of its marks (:class:`vsplan.methods.Knowledge`).
    """

    alpha: float | None = None
    barrier: Barrier = "smooth"
    goal_fraction: float = 0.5
    repulsion: bool = True
    a: float = 1.0
    b: float = 1.0
    step_px: float = 1.0
    min_step_px: float = 1e-6
    displacement_fraction: float = 0.5
    max_iterations: int | None = None
    budget_factor: float = 4.0
    stall_window: int = 200
    stall_fraction: float = 0.05
    mark_radius_m: float = 0.0

    def __post_init__(self) -> None:
        if self.barrier not in BARRIERS:
            raise ValueError(f"planner option barrier={self.barrier!r} must be one of {BARRIERS}")
        checks = {
            "alpha": self.alpha is None or self.alpha > 0,
            "goal_fraction": 0 < self.goal_fraction < 1,
            "a": self.a > 0,
            "b": self.b >= 0,
            "step_px": self.step_px > 0,
            "min_step_px": 0 < self.min_step_px <= self.step_px,
            "displacement_fraction": 0 < self.displacement_fraction < 1,
            "max_iterations": self.max_iterations is None or self.max_iterations >= 1,
            "budget_factor": self.budget_factor >= 1,
            "stall_window": self.stall_window >= 2,
            "stall_fraction": 0 <= self.stall_fraction < 1,
            "mark_radius_m": self.mark_radius_m >= 0,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or (value is not None and not math.isfinite(float(value))):
                raise ValueError(f"planner option {name}={value!r} is out of range")

    def for_image(self, width: int) -> PlannerOptions:
        """These options with ``alpha`` resolved for an image ``width`` px wide (:func:`default_alpha`)."""
        return self if self.alpha is not None else replace(self, alpha=default_alpha(width))


class ImageModel(Protocol):
    """What a planner gives the path generator."""

    def features(self, upsilon: Array) -> tuple[Array, Array, Array]:
        """``(p, depth, gRc)``: pixels (N, 2), depth-like (N,) (Z in m, or rho), rotation (3, 3)."""
        ...

    def jacobian(self, upsilon: Array, p: Array, depth: Array, gRc: Array) -> Array:
        """``ds/dUpsilon`` in pixels per Upsilon unit, shape (2N, 6)."""
        ...

    def kernel_data(self) -> tuple[int, Array, Array, float]:
        """``(kind, pts, nvec, d_star)`` for the compiled kernel (:mod:`vsplan.planning._kernels`)."""
        ...

    def depths_m(self, depth: Array) -> Array:
        """Metric depths ``Z`` (m), (N,), from the depth-like output of :meth:`features`."""
        ...


def border_clearance(
    model: ImageModel, upsilon_init: Array, K: Array, image_size: tuple[int, int], opts: PlannerOptions
) -> float:
    """The barrier's clearance (px) for this plan: the marks' image radius (Eq. 3's limits moved inwards).

    :func:`~vsplan.planning.potentials.mark_clearance_px` of ``opts.mark_radius_m`` at the marks' depths in
    the initial (``upsilon_init``) and the desired (``Upsilon = 0``) pose as the model estimates them
    (known target: ``Z`` from the poses; planar: ``rho d*-hat``, Eq. 8). Those are the extremes along the
    plan: on the 24 scenes of ``configs/sweeps/broad_targets_rendered.toml`` the largest ``f R / Z`` along
    the planned path exceeded the larger of the two ends by at most 0.1 px (0.7 px on the two scenes whose
    initial view is edge-on); the paths approach the target as they approach the goal.

    Raises
    ------
    PointOutsideImageError
        A mark of the initial or the desired image lies within the clearance of the border (its disk is
        not inside the image, so no plan can keep it there).
    """
    if opts.mark_radius_m == 0 or not opts.repulsion:
        return 0.0
    ends = [("s_init", upsilon_init), ("s_goal", np.zeros(6))]
    views = [(name, *model.features(np.asarray(u, dtype=float))[:2]) for name, u in ends]
    c = mark_clearance_px(K, opts.mark_radius_m, np.concatenate([model.depths_m(d) for _, _, d in views]))
    w, h = image_size
    for name, p, _ in views:
        m = np.minimum(np.minimum(p[:, 0], w - p[:, 0]), np.minimum(p[:, 1], h - p[:, 1]))
        if np.any(m <= c):
            j = int(np.argmin(m))
            raise PointOutsideImageError(
                f"{name}: mark {j} at ({p[j, 0]:.1f}, {p[j, 1]:.1f}) px is {m[j]:.1f} px from the border, within "
                f"its disk's image radius {c:.1f} px (mark radius {1e3 * opts.mark_radius_m:g} mm): its disk is "
                f"not inside the {w}x{h} image"
            )
    return c


def vec_norm(x: Array) -> float:
    """Euclidean norm of a short vector, summed in order (the kernel's ``_norm6``)."""
    return math.sqrt(float((x * x).sum()))


def path_step(upsilon: Array, force: Array, eps: float) -> Array:
    r"""One increment of the path, Eq. (1), shape (6,).

    .. math:: \Upsilon_{k+1} = \Upsilon_k + \varepsilon_k \frac{\mathbf{F}(\Upsilon_k)}{\|\mathbf{F}(\Upsilon_k)\|}
              \qquad (1)
    """
    return upsilon + eps * (force / vec_norm(force))


def repulsive_force_from_jacobian(J: Array, g: Array, b: float = 1.0) -> Array:
    r"""Repulsive force of the barrier Eq. (3) (sec. 2; sec. 3.2 with Eq. 9-10), shape (6,).

    .. math:: \mathbf{F}_r = -\mathbf{M}_\Upsilon^T \mathbf{L}^T \left(\frac{\partial V_r}{\partial
              \mathbf{s}}\right)^T = -\mathbf{J}_s^T \left(\frac{\partial V_r}{\partial \mathbf{s}}\right)^T

    ``J`` is ``ds/dUpsilon = L M_Upsilon`` (2N, 6) in px per Upsilon unit, ``g = (dV_r/ds)^T`` (2N,) in 1/px.
    """
    if not np.any(g):
        return np.zeros(6)
    return -(J * g[:, None]).sum(axis=0) * b


def repulsive_force(
    model: ImageModel,
    upsilon: Array,
    p: Array,
    depth: Array,
    gRc: Array,
    K: Array,
    lim: ImageLimits,
    alpha_je: Array | None = None,
    barrier: Barrier = "smooth",
) -> Array:
    """``F_r = -M^T L^T (dV_r/ds)^T`` for the model's image at ``upsilon``, shape (6,) (b = 1)."""
    g = repulsive_gradient_s(p[:, 0] - K[0, 2], p[:, 1] - K[1, 2], lim, alpha_je, barrier)
    return repulsive_force_from_jacobian(model.jacobian(upsilon, p, depth, gRc), g)


def image_rate(J: Array, direction: Array) -> float:
    """Image speed of the fastest point per unit step along ``direction`` (6,): ``max_j ||J_j d||`` (px)."""
    v = (J * direction[None, :]).sum(axis=1)
    return float(np.max(np.hypot(v[0::2], v[1::2])))


def iteration_budget(
    p_init: Array, p_goal: Array, thetau_init: Array, image_size: tuple[int, int], opts: PlannerOptions
) -> int:
    """Iteration cap derived from the problem when ``opts.max_iterations`` is ``None``.

    A lower bound of the fastest point's image path is ``L0 = max_j ||p_j,init - p_j,goal||`` plus the arc
    ``theta_init * r`` that a point at the image's half diagonal ``r`` sweeps through the initial rotation
    angle; the budget is ``ceil(budget_factor * L0 / step_px) + stall_window`` steps.
    """
    if opts.max_iterations is not None:
        return int(opts.max_iterations)
    w, h = image_size
    disp = float(np.max(np.hypot(p_init[:, 0] - p_goal[:, 0], p_init[:, 1] - p_goal[:, 1])))
    L0 = disp + float(np.linalg.norm(thetau_init)) * 0.5 * math.hypot(w, h)
    return int(math.ceil(opts.budget_factor * L0 / opts.step_px)) + int(opts.stall_window)


def generate_path(
    model: ImageModel,
    upsilon_init: Array,
    K: Array,
    image_size: tuple[int, int],
    opts: PlannerOptions,
    occlusion: OcclusionPotential | None = None,
    joints: ArmPlanningModel | None = None,
) -> dict:
    """Run Eq. (1) from ``upsilon_init`` to the goal ``Upsilon = 0`` (readable reference).

    With ``occlusion`` (:mod:`vsplan.planning.occlusion`) its force ``F_o`` is added to ``F_a + F_r`` and a
    step must also keep every mark outside every occluder's silhouette (``step_safe``); a desired mark within
    the margin raises :class:`~vsplan.planning.occlusion.OccludedGoalError`, and a plan that cannot step, or
    stalls, while ``F_o`` acts ends ``OCCLUDED``.

    With ``joints`` (the robot, :mod:`vsplan.planning.joint_limits`) the joints are tracked along the path,
    the joint-limit force ``F_q`` is added as well (T-RA 2002) and a step must also keep every joint inside its
    limits (:func:`~vsplan.planning.joint_limits.joint_step_safe`); when only the joints forbid every step the
    plan ends ``JOINT_LIMIT``.

    Returns
    -------
    dict
        ``status``, ``message``, ``max_iterations`` (the budget used) and per-step arrays ``upsilon``
        (steps, 6), ``features`` (steps, N, 2), ``depth`` (steps, N), ``gRc`` (steps, 3, 3),
        ``force_attractive``/``force_repulsive`` (steps, 6), ``margin_px`` (steps,), ``step_length`` (steps,).
    """
    run = _FieldRun(model, upsilon_init, K, image_size, opts, occlusion, joints)
    for k in range(run.budget):
        if run.step(k):
            break
    return run.result()


class _FieldRun:
    """The state of one :func:`generate_path` run: the current sample, the step rule and the records."""

    def __init__(self, model: ImageModel, upsilon_init: Array, K: Array, image_size: tuple[int, int],
                 opts: PlannerOptions, occlusion: OcclusionPotential | None,
                 joints: ArmPlanningModel | None) -> None:  # fmt: skip
        self.model, self.joints = model, joints
        K = np.asarray(K, dtype=float)
        self.opts = opts = opts.for_image(image_size[0])
        clearance = border_clearance(model, np.asarray(upsilon_init, dtype=float), K, image_size, opts)
        self.lim = lim = ImageLimits.from_intrinsics(K, image_size, opts.alpha, clearance)
        self.u0, self.v0 = u0, v0 = K[0, 2], K[1, 2]
        p_goal = model.features(np.zeros(6))[0]
        self.alpha_je = influence_distances(p_goal[:, 0] - u0, p_goal[:, 1] - v0, lim, opts.goal_fraction)
        ups = np.array(upsilon_init, dtype=float)
        if occlusion is not None and len(occlusion):
            check_goal_visible(occlusion, *model.features(np.zeros(6))[:2])
            check_goal_visible(occlusion, *model.features(ups)[:2], name="initial",
                               required_px=occlusion.clearance_px, upsilon=ups)  # fmt: skip
        else:
            occlusion = None
        self.occlusion = occlusion
        p, depth, gRc = model.features(ups)
        self.ups, self.p, self.depth, self.gRc = ups, p, depth, gRc
        self.q = None if joints is None else joints.q_init.copy()
        self.rec_fo: list[Array] = []
        self.rec_q, self.rec_fq = [self.q], []
        self.budget = iteration_budget(p, p_goal, ups[3:], image_size, opts)
        self.rec_om = [] if occlusion is None else [occlusion.min_distance(ups, p, depth)]
        self.rec_u, self.rec_p, self.rec_d, self.rec_R = [ups.copy()], [p], [depth], [gRc]
        self.rec_fa, self.rec_fr, self.rec_eps = [], [], [0.0]
        self.dist = [vec_norm(ups)]
        self.arc = [0.0]  # cumulative Upsilon length travelled, per sample
        self.status, self.message = PlanStatus.ITERATION_CAP, f"no convergence within {self.budget} steps"
        self.far = FAR_DIAGONALS * math.hypot(lim.u_M - lim.u_m, lim.v_M - lim.v_m)

    # -- the terms and the step rules ---------------------------------------------------------------------
    def margins(self, p: Array) -> Array:
        return self.lim.margin(p[:, 0] - self.u0, p[:, 1] - self.v0)

    def forces(self, ups: Array, p: Array, depth: Array, gRc: Array) -> tuple[Array, Array, Array]:
        """``J = ds/dUpsilon``, ``F_a`` (Eq. 2) and ``F_r`` (Eq. 3) at a sample."""
        opts = self.opts
        J = self.model.jacobian(ups, p, depth, gRc)
        fa = attractive_force(ups, opts.a)
        if opts.repulsion:
            g = repulsive_gradient_s(p[:, 0] - self.u0, p[:, 1] - self.v0, self.lim, self.alpha_je, opts.barrier)
            fr = repulsive_force_from_jacobian(J, g, opts.b)
        else:
            fr = np.zeros(6)
        return J, fa, fr

    def occ_force(self, ups: Array, p: Array, depth: Array, gRc: Array) -> Array:
        occ = self.occlusion
        return np.zeros(6) if occ is None else occ.force(self.model, ups, p, depth, gRc)

    def occ_ok(self, ups: Array, p: Array, depth: Array, cand: Array, p_new: Array, depth_new: Array) -> bool:
        return self.occlusion is None or self.occlusion.step_safe(ups, p, depth, p_new, depth_new, cand,
                                                                   self.opts.displacement_fraction)  # fmt: skip

    def joint_force(self, ups: Array, q: Array | None) -> Array:
        return np.zeros(6) if self.joints is None else self.joints.force(ups, q)

    def joints_ok(self, q: Array | None, q_new: Array | None) -> bool:
        return self.joints is None or joint_step_safe(self.joints, q, q_new, self.opts.displacement_fraction)

    def track(self, target: Array, q: Array | None) -> Array | None:
        return None if self.joints is None else self.joints.track(target, q, iterations=1)

    # -- one iteration ------------------------------------------------------------------------------------
    def step(self, k: int) -> bool:
        """Iteration ``k`` of Eq. (1): forces, the final step or a safe step, the stall test; True to stop."""
        opts, ups, p, depth, gRc, q = self.opts, self.ups, self.p, self.depth, self.gRc, self.q
        J, fa, fr = self.forces(ups, p, depth, gRc)
        fo = self.occ_force(ups, p, depth, gRc)
        self.rec_fa.append(fa)
        self.rec_fr.append(fr)
        self.rec_fo.append(fo)
        fq = self.joint_force(ups, q)
        self.rec_fq.append(fq)
        d = self.dist[-1]
        F = fa + fr + fo + fq
        nF = vec_norm(F)
        if nF == 0.0:
            self.status, self.message = PlanStatus.LOCAL_MINIMUM, f"zero total force at step {k}"
            return True
        direction = F / nF
        rate = image_rate(J, direction)
        no_fr = not (np.any(fr) or np.any(fo) or np.any(fq))
        if no_fr and rate * d <= opts.step_px and self._final_step(k, d):
            return True
        eps = opts.step_px / rate if rate > 0 else d
        if no_fr and d < eps:
            eps = d
        taken = self._safe_step(k, F, eps, rate)
        if taken is None:
            return True
        cand, p_new, depth_new, R_new, q_new, eps = taken
        self._accept(cand, p_new, depth_new, R_new, q_new, eps, vec_norm(cand))
        if not opts.repulsion and (
            np.any(depth_new <= 0) or np.any(np.hypot(p_new[:, 0] - self.u0, p_new[:, 1] - self.v0) > self.far)
        ):
            # Without the barrier, a point's image diverges as it approaches the camera plane (Z -> 0+).
            self.status, self.message = PlanStatus.DEGENERATE, f"a point went behind the camera at step {k + 1}"
            return True
        return self._stalled(k, fo)

    def _final_step(self, k: int, d: float) -> bool:
        """Straight onto the goal (F is along -Upsilon there, so this is Eq. (1) with eps = d) if safe."""
        opts, ups, p, depth, q = self.opts, self.ups, self.p, self.depth, self.q
        target = np.zeros(6)
        p_new, depth_new, R_new = self.model.features(target)
        q_new = self.track(target, q)
        ok = ((not opts.repulsion) or _safe(p, p_new, depth_new, self.margins, opts)) and self.joints_ok(q, q_new)
        if not (ok and self.occ_ok(ups, p, depth, target, p_new, depth_new)):
            return False
        self._accept(target, p_new, depth_new, R_new, q_new, d, 0.0)
        for rec in (self.rec_fa, self.rec_fr, self.rec_fo, self.rec_fq):
            rec.append(np.zeros(6))
        self.status, self.message = PlanStatus.CONVERGED, f"goal reached in {k + 1} steps"
        return True

    def _safe_step(self, k: int, F: Array, eps: float, rate: float) -> tuple | None:
        """The step of Eq. (1) along ``F``, halved from ``eps`` until every rule holds; None (status set) if it
        collapses below ``min_step_px``."""
        opts, ups, p, depth, q = self.opts, self.ups, self.p, self.depth, self.q
        while True:
            cand = path_step(ups, F, eps)
            p_new, depth_new, R_new = self.model.features(cand)
            q_new = self.track(cand, q)
            image_ok = not opts.repulsion or _safe(p, p_new, depth_new, self.margins, opts)
            occ_pass = self.occ_ok(ups, p, depth, cand, p_new, depth_new) if image_ok else False
            if image_ok and occ_pass and self.joints_ok(q, q_new):
                return cand, p_new, depth_new, R_new, q_new, eps
            eps *= 0.5
            if not eps * rate >= opts.min_step_px:  # NaN-safe: an infinite or undefined rate collapses too
                what = f"no step moving a point more than {opts.min_step_px:g} px"
                if not image_ok:
                    self.status, self.message = (
                        PlanStatus.STEP_COLLAPSE,
                        f"no border-safe step moving a point more than {opts.min_step_px:g} px at step {k}",
                    )
                elif not occ_pass:
                    self.status = PlanStatus.OCCLUDED
                    self.message = f"{what} keeps the marks off the occluders at step {k}"
                else:
                    self.status = PlanStatus.JOINT_LIMIT
                    self.message = f"{what} keeps the joints inside their limits at step {k}"
                return None

    def _accept(self, ups: Array, p: Array, depth: Array, gRc: Array, q: Array | None, eps: float,
                dist: float) -> None:  # fmt: skip
        """Make ``ups`` the current sample and record it."""
        self.ups, self.p, self.depth, self.gRc, self.q = ups, p, depth, gRc, q
        _append(self.rec_u, self.rec_p, self.rec_d, self.rec_R, self.rec_eps, ups, p, depth, gRc, eps)
        self.rec_q.append(q)
        if self.occlusion is not None:  # the step rule has just evaluated this pose (memoized)
            self.rec_om.append(self.occlusion.min_distance(ups, p, depth))
        self.dist.append(dist)
        self.arc.append(self.arc[-1] + eps)

    def _stalled(self, k: int, fo: Array) -> bool:
        """The local-minimum detector of :class:`PlannerOptions` (``stall_window``, ``stall_fraction``)."""
        dist, arc, W = self.dist, self.arc, self.opts.stall_window
        n = len(dist)
        if not (n > W and min(dist[: n - W]) - min(dist[n - W :])
                < self.opts.stall_fraction * (arc[-1] - arc[n - 1 - W])):  # fmt: skip
            return False
        self.status = PlanStatus.LOCAL_MINIMUM
        self.message = (
            f"no progress over the last {W} steps at step {k + 1}: ||Upsilon|| = {dist[-1]:.4f}, best {min(dist):.4f}"
        )
        if np.any(fo):
            self.status = PlanStatus.OCCLUDED
            gap = self.occlusion.min_distance(self.ups, self.p, self.depth)  # type: ignore[union-attr]
            self.message += f"; stalled against an occluder (a mark {gap:.1f} px from it)"
        return True

    # -- the output ---------------------------------------------------------------------------------------
    def result(self) -> dict:
        """The dictionary of :func:`generate_path` (forces completed at the last sample)."""
        n = len(self.rec_u)
        if len(self.rec_fa) < n:
            _, fa, fr = self.forces(self.ups, self.p, self.depth, self.gRc)
            self.rec_fa.append(fa)
            self.rec_fr.append(fr)
            self.rec_fo.append(self.occ_force(self.ups, self.p, self.depth, self.gRc))
            self.rec_fq.append(self.joint_force(self.ups, self.q))
        feats = np.array(self.rec_p)
        extra = {}
        if self.occlusion is not None:
            extra = {"force_occlusion": np.array(self.rec_fo[:n]), "occlusion_margin_px": np.array(self.rec_om)}
        if self.joints is not None:
            Q = np.array(self.rec_q)
            extra.update({"joints": Q, "joint_margin": self.joints.potential.margins(Q).min(axis=1),
                          "force_joint_limit": np.array(self.rec_fq[:n])})  # fmt: skip
        return {
            **extra, "status": self.status, "message": self.message, "max_iterations": self.budget,
            "upsilon": np.array(self.rec_u), "features": feats, "depth": np.array(self.rec_d),
            "gRc": np.array(self.rec_R), "force_attractive": np.array(self.rec_fa[:n]),
            "force_repulsive": np.array(self.rec_fr[:n]),
            "margin_px": self.lim.margin(feats[:, :, 0] - self.u0, feats[:, :, 1] - self.v0).min(axis=1)
            + self.lim.clearance,
            "step_length": np.array(self.rec_eps),
        }  # fmt: skip


def _safe(p: Array, p_new: Array, depth_new: Array, margins, opts: PlannerOptions) -> bool:
    """Step safety rule of :class:`PlannerOptions` (never cross the image border)."""
    if np.any(depth_new <= 0):
        return False
    m_new = margins(p_new)
    if np.any(m_new <= 0):
        return False
    disp = np.hypot(p_new[:, 0] - p[:, 0], p_new[:, 1] - p[:, 1])
    return bool(np.all(disp <= opts.displacement_fraction * margins(p)))


def _append(rec_u, rec_p, rec_d, rec_R, rec_eps, ups, p, depth, gRc, eps) -> None:
    rec_u.append(np.array(ups, dtype=float))
    rec_p.append(p)
    rec_d.append(depth)
    rec_R.append(gRc)
    rec_eps.append(float(eps))


def blend_endpoints(features: Array, s_init: Array, s_goal: Array, lam: Array, converged: bool) -> tuple:
    """Make the planned trajectory start on the measured initial points and end on the desired ones.

    The model's predictions differ from the measurements by the estimation residual (PnP or homography
    least squares; ~1e-9 px on exact data). The residual at each end is blended out linearly in the path
    parameter ``lam`` (normalized arc length, shape (steps,)). Returns ``(features, (r_init, r_goal))``
    with the residual norms in px.
    """
    r0 = s_init - features[0]
    r1 = s_goal - features[-1] if converged else np.zeros_like(r0)
    out = features + (1.0 - lam)[:, None, None] * r0[None] + lam[:, None, None] * r1[None]
    return out, (float(np.abs(r0).max()), float(np.abs(r1).max()))


def stack_poses(R: Array, t: Array) -> Array:
    """Homogeneous transforms (steps, 4, 4) from rotations (steps, 3, 3) and translations (steps, 3)."""
    M = np.zeros((R.shape[0], 4, 4))
    M[:, :3, :3] = R
    M[:, :3, 3] = t
    M[:, 3, 3] = 1.0
    return M


def build_result(method: str, path: dict, s_init, s_goal, K, image_size, opts: PlannerOptions, **extra):
    """Assemble a :class:`PlanResult` from :func:`generate_path`'s output."""
    status = path["status"]
    ups = path["upsilon"]
    dl = np.linalg.norm(np.diff(ups, axis=0), axis=1)
    c = np.concatenate(([0.0], np.cumsum(dl)))
    lam = c / c[-1] if c[-1] > 0 else np.zeros_like(c)
    features, resid = blend_endpoints(path["features"], s_init, s_goal, lam, status == PlanStatus.CONVERGED)
    opts = opts.for_image(image_size[0])
    lim = ImageLimits.from_intrinsics(K, image_size, opts.alpha)
    margin = lim.margin(features[:, :, 0] - K[0, 2], features[:, :, 1] - K[1, 2]).min(axis=1)
    message = path["message"]
    # The options as used: alpha and the iteration budget resolved.
    used = {**{f.name: getattr(opts, f.name) for f in fields(opts)}, "max_iterations": int(path["max_iterations"])}
    return PlanResult(
        method=method,
        status=status,
        upsilon=ups,
        features=features,
        force_attractive=path["force_attractive"],
        force_repulsive=path["force_repulsive"],
        margin_px=margin,
        step_length=path["step_length"],
        K=np.asarray(K, dtype=float),
        image_size=tuple(int(x) for x in image_size),
        endpoint_residual_px=resid,
        message=message,
        options=used,
        joint_positions=path.get("joints"),
        joint_margin=path.get("joint_margin"),
        force_joint_limit=path.get("force_joint_limit"),
        **extra,
    )
