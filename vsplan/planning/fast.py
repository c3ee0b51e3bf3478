"""Fast path of the path generator: Eq. (1)-(3) run by one compiled kernel (:mod:`vsplan.planning._kernels`).

The readable reference is :func:`vsplan.planning.core.generate_path` driving an
:class:`~vsplan.planning.core.ImageModel` (:class:`~vsplan.planning.known.KnownTargetModel`, sec. 2, or
:class:`~vsplan.planning.planar.PlanarTargetModel`, Eq. 9-11); the finite-difference tests check that one.
:func:`generate_path_fast` takes the same arguments, runs the same equations, step policy and stall detection
in a numba kernel, and returns the same dictionary; ``tests/test_planning_fast.py`` checks that both agree
(same status and number of steps, features to 1e-9 px, ``Upsilon`` to 1e-12).

The kernel does not import the model classes: a model hands it ``model.kernel_data()``
(:mod:`vsplan.planning.kinds`), so that ``known.py`` / ``planar.py`` import this module and not the reverse.

numba is imported on the first fast plan (not by ``import vsplan.planning``). The kernel is compiled once per
installation and cached on disk (``cache=True``); a fresh process then loads it. :func:`warmup` does that
ahead of time. This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import time
from types import ModuleType
from typing import Literal

import numpy as np

from vsplan._types import Array
from vsplan.planning.core import (
    FAR_DIAGONALS,
    ImageModel,
    PlannerOptions,
    border_clearance,
    generate_path,
    iteration_budget,
)
from vsplan.planning.joint_limits import ArmPlanningModel
from vsplan.planning.occlusion import OcclusionPotential, check_goal_visible
from vsplan.planning.potentials import ImageLimits, influence_distances
from vsplan.planning.result import PlanStatus

Implementation = Literal["fast", "reference"]
#: Accepted values of the planners' ``implementation`` argument.
IMPLEMENTATIONS: tuple[str, ...] = ("fast", "reference")

_KERNELS: ModuleType | None = None


def check_implementation(implementation: str) -> str:
    """Return ``implementation`` if it is one of :data:`IMPLEMENTATIONS`, else raise ``ValueError``."""
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"implementation must be one of {IMPLEMENTATIONS}, got {implementation!r}")
    return implementation


def kernels() -> ModuleType:
    """The compiled-kernel module, imported (and numba with it) on first use."""
    global _KERNELS
    if _KERNELS is None:
        try:
            from vsplan.planning import _kernels
        except ImportError as exc:  # pragma: no cover - numba is a declared dependency
            raise ImportError(
                "the fast planner needs numba (pip install numba); pass implementation='reference' to plan without it"
            ) from exc
        _KERNELS = _kernels
    return _KERNELS


def warmup() -> float:
    """Compile (or load from the on-disk cache) the fast kernel now; returns the seconds it took.

    Both planners share one compiled specialization, so one call readies both. Calling it again is free.
    """
    t0 = time.perf_counter()
    kn = kernels()
    pts = np.array([[-0.1, -0.1, 1.0], [0.1, -0.1, 1.0], [0.1, 0.1, 1.0], [-0.1, 0.1, 1.0]])
    m = 3
    out = _allocate(m, pts.shape[0])
    out[0][0] = [0.01, 0.0, 0.0, 0.0, 0.0, 0.01]
    alpha_je = np.full((pts.shape[0], 4), 30.0)
    kn.generate_path(
        kn.KNOWN,
        pts,
        np.zeros(3),
        1.0,
        800.0,
        800.0,
        320.0,
        240.0,
        -320.0,
        320.0,
        -240.0,
        240.0,
        alpha_je,
        kn.SMOOTH,
        True,
        1.0,
        1.0,
        1.0,
        1e-6,
        0.5,
        m - 1,
        200,
        0.05,
        FAR_DIAGONALS,
        *_joint_args(None, m),
        *_occlusion_args(None, m),
        *out,
    )
    return time.perf_counter() - t0


def _occlusion_args(occlusion: OcclusionPotential | None, rows: int) -> tuple:
    """The kernel's occlusion arguments (``occ, oX, ostarts, oclear, omargin, ogain, FO, OM``): the occluders'
    (:meth:`~vsplan.planning.occlusion.OcclusionPotential.kernel_data`), or empty ones (``occ = False``)."""
    if occlusion is None:
        return False, np.zeros((0, 3)), np.zeros(1, dtype=np.int64), 0.0, 1.0, 0.0, np.zeros((1, 6)), np.zeros(1)
    return (True, *occlusion.kernel_data(), np.zeros((rows, 6)), np.empty(rows))


def _joint_args(joints: ArmPlanningModel | None, rows: int) -> tuple:
    """The kernel's joint-limit arguments (``jl, jO, ..., Q, FQ``): the robot's, or empty ones (``jl = False``)."""
    if joints is None:
        e1 = np.zeros(0)
        return (False, np.zeros((0, 4, 4)), np.zeros((0, 3)), np.zeros(0, dtype=bool), np.eye(4), np.eye(4), e1, e1,
                e1, 1.0, np.eye(4), np.eye(4), np.eye(6), 0.0, 0.0, 0.0, np.zeros((1, 0)),
                np.zeros((1, 6)))  # fmt: skip
    O, A, rev, tip, base, lo, hi, beta, s, wMg, cMe, eVc, gain, ng, ns = joints.kernel_data()
    Q = np.empty((rows, joints.chain.n_dof))
    Q[0] = joints.q_init
    return (True, O, A, rev, tip, base, lo, hi, beta, float(s), wMg, cMe, eVc, float(gain), float(ng), float(ns), Q,
            np.zeros((rows, 6)))  # fmt: skip


def _allocate(rows: int, npts: int) -> tuple[Array, ...]:
    """Output buffers of the kernel: U, P, D, RR, FA, FR, EPS, DIST, ARC."""
    return (
        np.zeros((rows, 6)),
        np.empty((rows, npts, 2)),
        np.empty((rows, npts)),
        np.empty((rows, 3, 3)),
        np.empty((rows, 6)),
        np.empty((rows, 6)),
        np.empty(rows),
        np.empty(rows),
        np.empty(rows),
    )


def _kernel_features(kn: ModuleType, kind: int, pts: Array, nvec: Array, K: Array, ups: Array) -> Array:
    """The planned pixels (N, 2) at ``ups`` by the compiled :func:`vsplan.planning._kernels.features` (the model's
    ``features`` to rounding, without scipy's per-call cost)."""
    n = pts.shape[0]
    p, depth, R = np.empty((n, 2)), np.empty(n), np.empty((3, 3))
    kn.features(kind, pts, nvec, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), ups, p, depth, R)
    return p


def _model_data(model: ImageModel, K: Array) -> tuple[int, Array, Array, float]:
    """``(kind, pts, nvec, d_star)`` of a model (``model.kernel_data()``), for the kernel."""
    if not np.array_equal(np.asarray(model.K, dtype=float), K):  # type: ignore[attr-defined]
        raise ValueError("the fast path needs the model's intrinsics to be the K given to the path generator")
    if not hasattr(model, "kernel_data"):
        raise TypeError(f"the fast path needs a model with kernel_data(), not {type(model).__name__}")
    return model.kernel_data()


def generate_path_fast(
    model: ImageModel,
    upsilon_init: Array,
    K: Array,
    image_size: tuple[int, int],
    opts: PlannerOptions,
    joints: ArmPlanningModel | None = None,
    occlusion: OcclusionPotential | None = None,
) -> dict:
    """Compiled :func:`vsplan.planning.core.generate_path`: Eq. (1) with ``F = F_a + F_r`` (Eq. 2, 3)
    (``+ F_o`` with ``occlusion``, :mod:`vsplan.planning.occlusion`; ``+ F_q`` with ``joints``, the T-RA 2002
    joint-limit force).

    Parameters
    ----------
    model : ImageModel
        Image model with ``kernel_data()``: ``s(Upsilon)`` by projection (sec. 2) or by Eq. (11);
        ``ds/dUpsilon`` by Eq. (4) or Eq. (9) times ``M_Upsilon`` (Eq. 10). Its intrinsics must be ``K``.
    upsilon_init : ndarray, shape (6,)
        ``Upsilon_0``.
    K : ndarray, shape (3, 3)
    image_size : (int, int)
    opts : PlannerOptions
    joints : ArmPlanningModel, optional
    occlusion : OcclusionPotential, optional
        Its desired and initial marks are checked as the reference does (:class:`~vsplan.planning.occlusion.
        OccludedGoalError`).

    Returns
    -------
    dict
        Same keys, shapes and values (to rounding) as :func:`vsplan.planning.core.generate_path`.
    """
    K = np.asarray(K, dtype=float)
    opts = opts.for_image(image_size[0])
    ups0 = np.asarray(upsilon_init, dtype=float).reshape(6)
    lim = ImageLimits.from_intrinsics(K, image_size, opts.alpha, border_clearance(model, ups0, K, image_size, opts))
    kind, pts, nvec, d_star = _model_data(model, K)
    if occlusion is not None and len(occlusion):
        check_goal_visible(occlusion, *model.features(np.zeros(6))[:2])
        check_goal_visible(occlusion, *model.features(ups0)[:2], name="initial", required_px=occlusion.clearance_px,
                           upsilon=ups0)  # fmt: skip
    else:
        occlusion = None
    kn = kernels()
    fx, fy, u0, v0 = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    p_goal = _kernel_features(kn, kind, pts, nvec, K, np.zeros(6))
    p_init = _kernel_features(kn, kind, pts, nvec, K, ups0)
    alpha_je = np.ascontiguousarray(
        influence_distances(p_goal[:, 0] - u0, p_goal[:, 1] - v0, lim, opts.goal_fraction), dtype=float
    )
    budget = iteration_budget(p_init, p_goal, ups0[3:], image_size, opts)
    rows = budget + 1
    out = _allocate(rows, pts.shape[0])
    out[0][0] = ups0
    jargs = _joint_args(joints, rows)
    oargs = _occlusion_args(occlusion, rows)
    code, k, steps = kn.generate_path(
        kind,
        pts,
        nvec,
        d_star,
        fx,
        fy,
        u0,
        v0,
        lim.u_m,
        lim.u_M,
        lim.v_m,
        lim.v_M,
        alpha_je,
        kn.SMOOTH if opts.barrier == "smooth" else kn.PAPER,
        bool(opts.repulsion),
        float(opts.a),
        float(opts.b),
        float(opts.step_px),
        float(opts.min_step_px),
        float(opts.displacement_fraction),
        budget,
        int(opts.stall_window),
        float(opts.stall_fraction),
        FAR_DIAGONALS,
        *jargs,
        *oargs,
        *out,
    )
    U, P, D, RR, FA, FR, EPS, DIST, _ = (x[:steps].copy() for x in out)
    status, message = _status_message(code, k, DIST, opts, budget, float(oargs[-1][min(steps, len(oargs[-1])) - 1]))
    out_joints = {}
    if occlusion is not None:
        out_joints = {"force_occlusion": oargs[-2][:steps].copy(), "occlusion_margin_px": oargs[-1][:steps].copy()}
    if joints is not None:
        Q = jargs[-2][:steps].copy()
        out_joints |= {
            "joints": Q,
            "joint_margin": joints.potential.margins(Q).min(axis=1),
            "force_joint_limit": jargs[-1][:steps].copy(),
        }
    return {
        **out_joints,
        "status": status,
        "message": message,
        "max_iterations": budget,
        "upsilon": U,
        "features": P,
        "depth": D,
        "gRc": RR,
        "force_attractive": FA,
        "force_repulsive": FR,
        "margin_px": lim.margin(P[:, :, 0] - u0, P[:, :, 1] - v0).min(axis=1) + lim.clearance,
        "step_length": EPS,
    }


def _status_message(code: int, k: int, dist: Array, opts: PlannerOptions, budget: int,
                    gap: float) -> tuple[PlanStatus, str]:  # fmt: skip
    """The reference's status and message for a kernel status code (``gap``: the last sample's smallest mark
    distance to a silhouette, px)."""
    kn = kernels()
    if code == kn.CONVERGED:
        return PlanStatus.CONVERGED, f"goal reached in {k + 1} steps"
    if code == kn.ZERO_FORCE:
        return PlanStatus.LOCAL_MINIMUM, f"zero total force at step {k}"
    if code == kn.JOINT_LIMIT:
        return PlanStatus.JOINT_LIMIT, (
            f"no step moving a point more than {opts.min_step_px:g} px keeps the joints inside their limits at step {k}"
        )
    if code == kn.STEP_COLLAPSE:
        return PlanStatus.STEP_COLLAPSE, (
            f"no border-safe step moving a point more than {opts.min_step_px:g} px at step {k}"
        )
    if code == kn.DEGENERATE:
        return PlanStatus.DEGENERATE, f"a point went behind the camera at step {k + 1}"
    if code == kn.OCCLUDED:
        return PlanStatus.OCCLUDED, (
            f"no step moving a point more than {opts.min_step_px:g} px keeps the marks off the occluders at step {k}"
        )
    if code in (kn.STALL, kn.OCCLUDED_STALL):
        W = opts.stall_window
        msg = f"no progress over the last {W} steps at step {k + 1}: ||Upsilon|| = {dist[-1]:.4f}"
        msg += f", best {dist.min():.4f}"
        if code == kn.STALL:
            return PlanStatus.LOCAL_MINIMUM, msg
        return PlanStatus.OCCLUDED, f"{msg}; stalled against an occluder (a mark {gap:.1f} px from it)"
    return PlanStatus.ITERATION_CAP, f"no convergence within {budget} steps"


def run_path_generator(
    model: ImageModel,
    upsilon_init: Array,
    K: Array,
    image_size: tuple[int, int],
    opts: PlannerOptions,
    implementation: str = "fast",
    occlusion: OcclusionPotential | None = None,
    joints: ArmPlanningModel | None = None,
) -> dict:
    """:func:`generate_path_fast` (``"fast"``) or the reference :func:`~vsplan.planning.core.generate_path`.

    Both carry the occlusion term (``occlusion``, :mod:`vsplan.planning.occlusion`) and the joint-limit term
    (``joints``).
    """
    check_implementation(implementation)
    if implementation == "reference":
        return generate_path(model, upsilon_init, K, image_size, opts, occlusion=occlusion, joints=joints)
    return generate_path_fast(model, upsilon_init, K, image_size, opts, joints, occlusion)
