"""The potential-field path generator shared by both planners: Eq. (1) with a border-safe step policy.

A planner supplies an :class:`ImageModel`: the planned image points ``s(Upsilon)`` (pixels) and their
Jacobian ``ds/dUpsilon`` (Eq. (4)/(9) times ``M_Upsilon``, sec. 2 / Eq. (10)). This module turns them into
the path ``Upsilon_0 .. Upsilon_K`` by

    Upsilon_{k+1} = Upsilon_k + eps_k F(Upsilon_k) / ||F(Upsilon_k)||        (Eq. 1)

with ``F = F_a + F_r`` (Eq. 2, Eq. 3). :func:`generate_path` is the readable reference; the planners run
:func:`vsplan.planning.fast.generate_path_fast` by default, a compiled transcription with the same contract
and the same path to rounding (``tests/test_planning_fast.py``). This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Protocol

import numpy as np

from vsplan._types import Array
from vsplan.planning.joint_limits import ArmPlanningModel, joint_step_safe
from vsplan.planning.occlusion import OcclusionPotential, check_goal_visible
from vsplan.planning.potentials import ImageLimits, repulsive_gradient_s
from vsplan.planning.result import PlanResult, PlanStatus


def default_alpha(width: int) -> float:
    """Barrier influence distance (px) when none is given: 50 px per 640 px of image width.

    It acts on the mark centres, so it must exceed the marks' image radius (~20 px for the paper's disks at
    640x480) plus the tracking error, and stay below the desired image's margin (else the goal lies inside
    the barrier).
    """
    return 50.0 * width / 640.0


@dataclass(frozen=True)
class PlannerOptions:
    """Settings of the path generator.

    Attributes
    ----------
    alpha : float or None
        Influence distance of the image edges (px), Eq. (3). None: :func:`default_alpha` of the image
        width (resolved by :meth:`for_image`, which the planners call).
    repulsion : bool
        Use the field-of-view barrier. ``False`` reproduces the paper's Figure 4c (the path is a straight
        line in Upsilon and points may leave the image; no border check is made).
    a : float
        Attractive gain of Eq. (2).
    b : float
        Weight of the repulsive force (the paper uses 1).
    step : float
        Nominal step length ``eps`` of Eq. (1), in Upsilon units (m or d* for translation, rad for rotation).
        Where the barrier switches on and off at the edge of its region ``C`` (Eq. 3 is discontinuous there),
        the path zig-zags with an amplitude proportional to ``eps``: measured on the paper's case, the largest
        second difference of the planned points is 15.6 px at 0.01, 4.1 px at 0.002 (the default, ~1700
        steps, ~4 ms per plan with the compiled kernel).
    min_step : float
        The step policy halves ``eps`` until the step is safe; below ``min_step`` the plan fails with
        ``STEP_COLLAPSE``.
    displacement_fraction : float
        Step safety rule: no planned point may move by more than this fraction of its current distance to
        the image border in one step, and every point must stay strictly inside. Since a point moves along
        a nearly straight segment within a step, it can then never cross the border (docs/DESIGN.md, hazards).
    max_iterations : int
        Iteration cap (``ITERATION_CAP``).
    stall_window : int
        Local-minimum detector: over this many steps, ...
    stall_fraction : float
        ... the best distance to the goal ``||Upsilon||`` must improve by at least
        ``stall_fraction * stall_window * step``, or the plan ends with ``LOCAL_MINIMUM``.
    """

    alpha: float | None = None
    repulsion: bool = True
    a: float = 1.0
    b: float = 1.0
    step: float = 0.002
    min_step: float = 1e-7
    displacement_fraction: float = 0.5
    max_iterations: int = 5000
    stall_window: int = 200
    stall_fraction: float = 0.05

    def __post_init__(self) -> None:
        checks = {
            "alpha": self.alpha is None or self.alpha > 0,
            "a": self.a > 0,
            "b": self.b >= 0,
            "step": self.step > 0,
            "min_step": 0 < self.min_step <= self.step,
            "displacement_fraction": 0 < self.displacement_fraction < 1,
            "max_iterations": self.max_iterations >= 1,
            "stall_window": self.stall_window >= 2,
            "stall_fraction": 0 <= self.stall_fraction < 1,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or (value is not None and not np.isfinite(float(value))):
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


def repulsive_force(
    model: ImageModel, upsilon: Array, p: Array, depth: Array, gRc: Array, K: Array, lim: ImageLimits
) -> Array:
    """``F_r = -M^T L^T (dV_r/ds)^T`` (sec. 2, and sec. 3.2 with Eq. 9-10), shape (6,).

    ``(dV_r/ds)`` is taken in centred pixels; ``ds/dUpsilon = L M`` comes from the model.
    """
    g = repulsive_gradient_s(p[:, 0] - K[0, 2], p[:, 1] - K[1, 2], lim)
    if not np.any(g):
        return np.zeros(6)
    return -(model.jacobian(upsilon, p, depth, gRc).T @ g)


def generate_path(
    model: ImageModel,
    upsilon_init: Array,
    K: Array,
    image_size: tuple[int, int],
    opts: PlannerOptions,
    occlusion: OcclusionPotential | None = None,
    joints: ArmPlanningModel | None = None,
) -> dict:
    """Run Eq. (1) from ``upsilon_init`` to the goal ``Upsilon = 0``.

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
        ``status``, ``message`` and per-step arrays ``upsilon`` (steps, 6), ``features`` (steps, N, 2),
        ``depth`` (steps, N), ``gRc`` (steps, 3, 3), ``force_attractive``/``force_repulsive`` (steps, 6),
        ``margin_px`` (steps,), ``step_length`` (steps,).
    """
    K = np.asarray(K, dtype=float)
    lim = ImageLimits.from_intrinsics(K, image_size, opts.alpha)
    u0, v0 = K[0, 2], K[1, 2]

    def margins(p: Array) -> Array:
        return lim.margin(p[:, 0] - u0, p[:, 1] - v0)

    ups = np.array(upsilon_init, dtype=float)
    if occlusion is not None and len(occlusion):
        check_goal_visible(occlusion, *model.features(np.zeros(6))[:2])
        check_goal_visible(occlusion, *model.features(ups)[:2], name="initial",
                           required_px=occlusion.clearance_px, upsilon=ups)
    else:
        occlusion = None

    def occ_force(ups: Array, p: Array, depth: Array, gRc: Array) -> Array:
        return np.zeros(6) if occlusion is None else occlusion.force(model, ups, p, depth, gRc)

    def occ_ok(p: Array, depth: Array, cand: Array, p_new: Array, depth_new: Array) -> bool:
        return occlusion is None or occlusion.step_safe(ups, p, depth, p_new, depth_new, cand,
                                                         opts.displacement_fraction)

    p, depth, gRc = model.features(ups)
    rec_fo: list[Array] = []
    q = None if joints is None else joints.q_init.copy()
    rec_q, rec_fq = [q], []

    def joint_force(ups: Array, q: Array | None) -> Array:
        return np.zeros(6) if joints is None else joints.force(ups, q)

    def joints_ok(q: Array | None, q_new: Array | None) -> bool:
        return joints is None or joint_step_safe(joints, q, q_new, opts.displacement_fraction)

    rec_om = [] if occlusion is None else [occlusion.min_distance(ups, p, depth)]

    def occ_record() -> None:
        if occlusion is not None:  # the step rule has just evaluated this pose (memoized)
            rec_om.append(occlusion.min_distance(ups, p, depth))
    rec_u, rec_p, rec_d, rec_R = [ups.copy()], [p], [depth], [gRc]
    rec_fa, rec_fr, rec_m, rec_eps = [], [], [margins(p)], [0.0]
    dist = [float(np.linalg.norm(ups))]
    status, message = PlanStatus.ITERATION_CAP, f"no convergence within {opts.max_iterations} steps"

    for k in range(opts.max_iterations):
        fa = -opts.a * ups
        fr = repulsive_force(model, ups, p, depth, gRc, K, lim) * opts.b if opts.repulsion else np.zeros(6)
        fo = occ_force(ups, p, depth, gRc)
        rec_fo.append(fo)
        fq = joint_force(ups, q)
        rec_fa.append(fa)
        rec_fr.append(fr)
        rec_fq.append(fq)
        d = dist[-1]
        if d <= opts.step and not np.any(fr) and not np.any(fo) and not np.any(fq):
            # Final step: straight onto the goal (F is along -Upsilon there, so this is Eq. (1) with eps = d).
            target = np.zeros(6)
            p_new, depth_new, R_new = model.features(target)
            q_new = None if joints is None else joints.track(target, q, iterations=1)
            ok = ((not opts.repulsion) or _safe(p, p_new, depth_new, margins, opts)) and joints_ok(q, q_new)
            if ok and occ_ok(p, depth, target, p_new, depth_new):
                ups, p, depth, gRc, q = target, p_new, depth_new, R_new, q_new
                _append(rec_u, rec_p, rec_d, rec_R, rec_m, rec_eps, ups, p, depth, gRc, margins(p), d)
                rec_q.append(q)
                occ_record()
                dist.append(0.0)
                rec_fa.append(np.zeros(6))
                rec_fr.append(np.zeros(6))
                rec_fo.append(np.zeros(6))
                rec_fq.append(np.zeros(6))
                status, message = PlanStatus.CONVERGED, f"goal reached in {k + 1} steps"
                break
        F = fa + fr + fo + fq
        nF = float(np.linalg.norm(F))
        if nF == 0.0:
            status, message = PlanStatus.LOCAL_MINIMUM, f"zero total force at step {k}"
            break
        direction = F / nF
        eps = min(opts.step, d) if not (np.any(fr) or np.any(fo) or np.any(fq)) else opts.step
        while True:
            cand = ups + eps * direction
            p_new, depth_new, R_new = model.features(cand)
            q_new = None if joints is None else joints.track(cand, q, iterations=1)
            image_ok = not opts.repulsion or _safe(p, p_new, depth_new, margins, opts)
            occ_pass = occ_ok(p, depth, cand, p_new, depth_new) if image_ok else False
            if image_ok and occ_pass and joints_ok(q, q_new):
                break
            eps *= 0.5
            if eps < opts.min_step:
                if image_ok:
                    if not occ_pass:
                        status = PlanStatus.OCCLUDED
                        message = f"no step longer than {opts.min_step:g} keeps the marks off the occluders at step {k}"
                    else:
                        status = PlanStatus.JOINT_LIMIT
                        message = (f"no step longer than {opts.min_step:g} keeps the joints inside their limits at "
                                   f"step {k}")
                else:
                    status = PlanStatus.STEP_COLLAPSE
                    message = f"no border-safe step longer than {opts.min_step:g} at step {k}"
                break
        if status in (PlanStatus.STEP_COLLAPSE, PlanStatus.OCCLUDED, PlanStatus.JOINT_LIMIT):
            break
        ups, p, depth, gRc, q = cand, p_new, depth_new, R_new, q_new
        _append(rec_u, rec_p, rec_d, rec_R, rec_m, rec_eps, ups, p, depth, gRc, margins(p), eps)
        rec_q.append(q)
        occ_record()
        dist.append(float(np.linalg.norm(ups)))
        if not opts.repulsion and np.any(depth <= 0):
            status, message = PlanStatus.DEGENERATE, f"a point went behind the camera at step {k + 1}"
            break
        n = len(dist)
        W = opts.stall_window
        if n > W and min(dist[: n - W]) - min(dist[n - W :]) < opts.stall_fraction * W * opts.step:
            status = PlanStatus.LOCAL_MINIMUM
            message = (
                f"no progress over the last {W} steps at step {k + 1}: ||Upsilon|| = {dist[-1]:.4f}, "
                f"best {min(dist):.4f}"
            )
            if np.any(fo):
                status = PlanStatus.OCCLUDED
                gap = occlusion.min_distance(ups, p, depth)  # type: ignore[union-attr]
                message += f"; stalled against an occluder (a mark {gap:.1f} px from it)"
            break

    # Forces at the last sample (for a complete per-step record).
    while len(rec_fa) < len(rec_u):
        rec_fa.append(-opts.a * ups)
        rec_fr.append(
            repulsive_force(model, ups, p, depth, gRc, K, lim) * opts.b if opts.repulsion else np.zeros(6)
        )
        rec_fo.append(occ_force(ups, p, depth, gRc))
        rec_fq.append(joint_force(ups, q))
    extra = {}
    if occlusion is not None:
        extra = {
            "force_occlusion": np.array(rec_fo[: len(rec_u)]),
            "occlusion_margin_px": np.array(rec_om),
        }
    if joints is not None:
        Q = np.array(rec_q)
        extra.update({
            "joints": Q,
            "joint_margin": joints.potential.margins(Q).min(axis=1),
            "force_joint_limit": np.array(rec_fq[: len(rec_u)]),
        })
    return {
        **extra,
        "status": status,
        "message": message,
        "upsilon": np.array(rec_u),
        "features": np.array(rec_p),
        "depth": np.array(rec_d),
        "gRc": np.array(rec_R),
        "force_attractive": np.array(rec_fa[: len(rec_u)]),
        "force_repulsive": np.array(rec_fr[: len(rec_u)]),
        "margin_px": np.array([m.min() for m in rec_m]),
        "step_length": np.array(rec_eps),
    }


def _safe(p: Array, p_new: Array, depth_new: Array, margins, opts: PlannerOptions) -> bool:
    """Step safety rule of :class:`PlannerOptions` (never cross the image border)."""
    if np.any(depth_new <= 0):
        return False
    m_new = margins(p_new)
    if np.any(m_new <= 0):
        return False
    disp = np.hypot(p_new[:, 0] - p[:, 0], p_new[:, 1] - p[:, 1])
    return bool(np.all(disp <= opts.displacement_fraction * margins(p)))


def _append(rec_u, rec_p, rec_d, rec_R, rec_m, rec_eps, ups, p, depth, gRc, m, eps) -> None:
    rec_u.append(np.array(ups, dtype=float))
    rec_p.append(p)
    rec_d.append(depth)
    rec_R.append(gRc)
    rec_m.append(m)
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
    lim = ImageLimits.from_intrinsics(K, image_size, opts.alpha)
    margin = lim.margin(features[:, :, 0] - K[0, 2], features[:, :, 1] - K[1, 2]).min(axis=1)
    message = path["message"]
    goal_margin = float(lim.margin(s_goal[:, 0] - K[0, 2], s_goal[:, 1] - K[1, 2]).min())
    if opts.repulsion and status != PlanStatus.CONVERGED and goal_margin <= opts.alpha:
        message += (
            f"; the desired image is {goal_margin:.1f} px from the border, within alpha = {opts.alpha:g} px: "
            "the goal lies inside the barrier, so it is not a minimum of V (reduce alpha)"
        )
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
        options=asdict(opts),
        joint_positions=path.get("joints"),
        joint_margin=path.get("joint_margin"),
        force_joint_limit=path.get("force_joint_limit"),
        **extra,
    )
