"""Which planner makes a plan: the potential field (Eq. 1), the global search, or the field then the search.

``strategy`` (the config's ``plan.strategy``):

* ``"field"``: the paper's potential field alone (:func:`vsplan.planning.fast.run_path_generator`);
* ``"global"``: the sampling-based search in the pose space (:mod:`vsplan.planning.global_search`), its path
  refined by the field;
* ``"auto"`` (default): the field first; the search only when the field ends in a local minimum
  (``no_progress``), against an occluder (``occluded``), at a joint limit (``joint_limit``) or out of its
  derived iteration budget (``iteration_cap`` with ``max_iterations`` unset). A plan the
  field finds is returned unchanged, so scenes the field solves give the same plans as ``"field"``.

A search that finds no path within its budget ends ``NO_PATH_FOUND`` (its message names the budget), never a
success.

Near an occluder a converged path is **subdivided** (:func:`subdivide_near_occluders`): the field's step rule
bounds the marks' image motion per sample, not the silhouettes'; a plate near the camera plane sweeps 25-30x
faster than the marks (configs/sweeps/occluders.toml trial 99: ~70 px per sample of 2.5 px). Between two
samples where a silhouette comes within the occlusion potential's reach of a mark, samples are inserted
(linearly in ``Upsilon``) so that no vertex moves more than the search's vertex resolution
(``max(step_px, occlusion_margin_px / 2)`` of :class:`~vsplan.planning.global_search.SearchOptions`, as its
resampled paths), and every inserted sample is checked: a mark within the clearance of a silhouette there
makes the plan ``OCCLUDED``. The servo, which tracks one sample per period, then slows down where the silhouette
moves fast. This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import hashlib
from typing import Literal

import numpy as np

from vsplan._types import Array
from vsplan.planning.core import ImageModel, PlannerOptions
from vsplan.planning.fast import run_path_generator
from vsplan.planning.global_search import (
    Constraints,
    SearchOptions,
    refine_with_field,
    resample,
    search_path,
    shortcut,
    states_path,
)
from vsplan.planning.joint_limits import ArmPlanningModel
from vsplan.planning.occlusion import Z_NEAR, OcclusionPotential
from vsplan.planning.result import PlanStatus

Strategy = Literal["field", "global", "auto"]
#: Accepted values of ``strategy``.
STRATEGIES: tuple[str, ...] = ("field", "global", "auto")
#: Field outcomes after which ``"auto"`` runs the global search: a stall, an occluder or a joint limit in the way.
#: Also :attr:`PlanStatus.ITERATION_CAP` when the budget was the derived one (``max_iterations`` None: the field
#: still descending, e.g. along an occluder's margin), never a cap the caller set (:func:`searches_after`).
SEARCH_AFTER = (PlanStatus.LOCAL_MINIMUM, PlanStatus.OCCLUDED, PlanStatus.JOINT_LIMIT)


def searches_after(status: PlanStatus | str, opts: PlannerOptions) -> bool:
    """Whether ``"auto"`` runs the global search after the field ended ``status``: one of :data:`SEARCH_AFTER`,
    or the derived iteration budget spent (a ``max_iterations`` the caller set is their budget)."""
    if PlanStatus(status) == PlanStatus.ITERATION_CAP:
        return opts.max_iterations is None
    return PlanStatus(status) in SEARCH_AFTER


def check_strategy(strategy: str) -> str:
    """Return ``strategy`` if it is one of :data:`STRATEGIES`, else raise ``ValueError``."""
    if strategy not in STRATEGIES:
        raise ValueError(f"plan strategy must be one of {STRATEGIES}, got {strategy!r}")
    return strategy


def default_rng(upsilon_init: Array) -> np.random.Generator:
    """The search's generator when the caller passes none: seeded from the bytes of ``Upsilon_0`` (the same
    scene gives the same plan)."""
    digest = hashlib.sha256(np.asarray(upsilon_init, dtype=float).tobytes()).digest()
    return np.random.default_rng(np.random.SeedSequence(int.from_bytes(digest[:16], "little")))


def plan_path(
    model: ImageModel,
    upsilon_init: Array,
    K: Array,
    image_size: tuple[int, int],
    opts: PlannerOptions,
    implementation: str = "fast",
    occlusion: OcclusionPotential | None = None,
    joints: ArmPlanningModel | None = None,
    strategy: str = "auto",
    search: SearchOptions | None = None,
    rng: np.random.Generator | None = None,
) -> dict:
    """The path dictionary of :func:`vsplan.planning.core.generate_path` made by ``strategy`` (module docstring).

    Parameters
    ----------
    model, upsilon_init, K, image_size, opts, implementation, occlusion, joints
        As for :func:`vsplan.planning.fast.run_path_generator`.
    strategy : {"field", "global", "auto"}
    search : SearchOptions, optional
        The global planner's settings (default :class:`~vsplan.planning.global_search.SearchOptions`).
    rng : numpy.random.Generator, optional
        The search's random source; default :func:`default_rng` of ``upsilon_init``.

    Returns
    -------
    dict
        The field's dictionary, or the refined search path's (``message`` says which planner made it).
    """
    check_strategy(strategy)
    opts = opts.for_image(image_size[0])
    ups0 = np.asarray(upsilon_init, dtype=float).reshape(6)

    def field(u: Array, arm: ArmPlanningModel | None) -> dict:
        return run_path_generator(model, u, K, image_size, opts, implementation, occlusion=occlusion, joints=arm)

    search = SearchOptions() if search is None else search

    def finish(path: dict) -> dict:
        v_step = max(opts.step_px, 0.5 * search.occlusion_margin_px)
        return subdivide_near_occluders(path, model, occlusion, image_size, v_step, joints)

    first = None
    if strategy != "global":
        first = finish(field(ups0, joints))
        if strategy == "field" or not searches_after(first["status"], opts):
            return first
    rng = default_rng(ups0) if rng is None else rng
    cons = Constraints(model, ups0, np.asarray(K, dtype=float), image_size, opts, search, occlusion, joints)
    found = search_path(cons, ups0, rng)
    dense = None
    if found.waypoints is not None:
        dense = resample(cons, shortcut(cons, found.waypoints, search.shortcuts, rng), opts.step_px)
        if dense is None:  # a shortcut's joint path did not hold once tracked from the start
            dense = resample(cons, found.waypoints, opts.step_px)
    prefix = "" if first is None else f"field: {first['status']} ({first['message']}); "
    if dense is None:
        out = first if first is not None else states_path(cons, [cons.evaluate(ups0, None)], opts)
        return {**out, "status": PlanStatus.NO_PATH_FOUND,
                "message": f"{prefix}global planner: {found.message}"}  # fmt: skip
    path, k = refine_with_field(cons, *dense, field, opts)
    path = finish(path)
    if path["status"] != PlanStatus.CONVERGED:
        return {**path, "message": f"{prefix}global planner: {found.message}; {path['message']}"}
    where = "the search path alone" if k is None else f"the field from sample {k} of the search path"
    samples = len(path["upsilon"])
    path["message"] = f"{prefix}global planner: {found.message}; {where}; goal reached in {samples} samples"
    return path


def subdivide_near_occluders(path: dict, model: ImageModel, occlusion: OcclusionPotential | None,
                             image_size: tuple[int, int], vertex_step_px: float,
                             joints: ArmPlanningModel | None = None) -> dict:  # fmt: skip
    """A converged path with samples inserted where an occluder's silhouette near a mark moves fast (module
    docstring); other paths are returned unchanged.

    Parameters
    ----------
    path : dict
        A path dictionary of :func:`vsplan.planning.core.generate_path` (with ``occlusion_margin_px``).
    model : ImageModel
    occlusion : OcclusionPotential or None
    image_size : (int, int)
    vertex_step_px : float
        Largest image motion (px) of an occluder vertex between two samples near a silhouette.
    joints : ArmPlanningModel, optional
        The joints are interpolated linearly between the samples (their box limits are convex).

    Returns
    -------
    dict
        The path (inserted samples carry the previous sample's forces and an equal share of its step length);
        ``OCCLUDED`` if an inserted sample has a mark within the clearance of a silhouette.
    """
    if occlusion is None or not len(occlusion) or path["status"] != PlanStatus.CONVERGED:
        return path
    U, om = path["upsilon"], path["occlusion_margin_px"]
    q = _vertex_images(occlusion, U, path["gRc"])
    dv = np.sqrt(np.sum((q[1:] - q[:-1]) ** 2, axis=2))  # (segments, vertices); NaN: an occluder not in front
    dv = np.max(np.where(np.isfinite(dv), dv, 0.0), axis=1, initial=0.0)
    # A segment is near a silhouette when the silhouette can come within the potential's reach of a mark on it.
    near = np.minimum(om[:-1], om[1:]) - dv < occlusion.clearance_px + occlusion.margin_px
    counts = np.where(near, np.maximum(1, np.ceil(dv / vertex_step_px)), 1).astype(int)
    if np.all(counts == 1):
        return path
    return _insert_samples(path, counts, model, occlusion, image_size, joints)


def _vertex_images(occlusion: OcclusionPotential, U: Array, R: Array) -> Array:
    """Every occluder vertex's image (S, V, 2) px at the poses ``U`` (S, 6) with ``gRc`` ``R`` (S, 3, 3); NaN for
    an occluder not entirely in front of the camera."""
    X, starts = occlusion.kernel_data()[:2]
    K = occlusion.K
    cX = np.matmul(X[None] - U[:, None, :3], R)  # rows gRc^T (gX - gtc), per pose (S, V, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.stack((K[0, 0] * cX[..., 0] / cX[..., 2] + K[0, 2], K[1, 1] * cX[..., 1] / cX[..., 2] + K[1, 2]), -1)
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        q[np.any(cX[:, a:b, 2] <= Z_NEAR, axis=1), a:b] = np.nan
    return q


def _evaluate(model: ImageModel, occlusion: OcclusionPotential, out: dict, rows: Array) -> None:
    """``features``, ``depth``, ``gRc`` and ``occlusion_margin_px`` of ``out`` at the samples ``rows``, evaluated
    at their ``upsilon`` by the compiled kernels (the model's ``features`` and the potential's ``min_distance``
    to rounding, :func:`vsplan.planning._search_kernels.sample_states`)."""
    from vsplan.planning import _search_kernels  # numba, imported with the first subdivided plan

    kind, pts, nvec, _ = model.kernel_data()
    K = np.asarray(model.K, dtype=float)  # type: ignore[attr-defined]
    X, starts, clearance, margin, _ = occlusion.kernel_data()
    U = np.ascontiguousarray(out["upsilon"][rows])
    n = len(rows)
    P, D, R, om = np.empty((n, pts.shape[0], 2)), np.empty((n, pts.shape[0])), np.empty((n, 3, 3)), np.empty(n)
    _search_kernels.sample_states(kind, pts, nvec, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                                  U, X, starts, clearance + margin, P, D, R, om)  # fmt: skip
    out["features"][rows], out["depth"][rows], out["gRc"][rows], out["occlusion_margin_px"][rows] = P, D, R, om


def _insert_samples(path: dict, counts: Array, model: ImageModel, occlusion: OcclusionPotential,
                    image_size: tuple[int, int], joints: ArmPlanningModel | None) -> dict:  # fmt: skip
    """``path`` with ``counts[k] - 1`` samples inserted between samples ``k`` and ``k + 1`` (linear in ``Upsilon``
    and the joints), each evaluated by the model and checked against the occluders."""
    # The path parameter of every output sample: k + i / counts[k] for i < counts[k], then the last sample.
    part = np.repeat(np.arange(len(counts)), counts)
    first = np.cumsum(counts) - counts
    src = np.append(part + (np.arange(len(part)) - first[part]) / counts[part], float(len(counts)))
    kk = np.floor(src).astype(int)
    frac = src - kk
    nxt = np.minimum(kk + 1, len(counts))
    out = {key: (value[kk] if isinstance(value, np.ndarray) else value) for key, value in path.items()}
    U = path["upsilon"]
    new = np.flatnonzero(frac > 0)
    out["upsilon"][new] = (1.0 - frac[new, None]) * U[kk[new]] + frac[new, None] * U[nxt[new]]
    seg = np.ceil(src[1:]).astype(int) - 1
    out["step_length"][1:] = path["step_length"][seg + 1] / counts[seg]
    _evaluate(model, occlusion, out, new)
    w, h = image_size
    P = out["features"][new]
    border = np.minimum(np.minimum(P[..., 0], w - P[..., 0]), np.minimum(P[..., 1], h - P[..., 1]))  # (new, N) px
    out["margin_px"][new] = border.min(axis=1)
    if joints is not None and "joints" in path:
        Q = path["joints"]
        out["joints"][new] = (1.0 - frac[new, None]) * Q[kk[new]] + frac[new, None] * Q[nxt[new]]
        out["joint_margin"][new] = joints.potential.margins(out["joints"][new]).min(axis=1)
    bad = new[out["occlusion_margin_px"][new] <= occlusion.clearance_px]
    if len(bad):
        i = int(bad[0])
        out["status"] = PlanStatus.OCCLUDED
        out["message"] = (
            f"a mark is {out['occlusion_margin_px'][i]:.1f} px from an occluder's silhouette between "
            f"samples {int(kk[i])} and {int(kk[i]) + 1} (clearance {occlusion.clearance_px:g} px)"
        )
    return out
