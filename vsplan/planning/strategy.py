"""Which planner makes a plan: the potential field (Eq. 1), the global search, or the field then the search.

``strategy`` (the config's ``plan.strategy``):

* ``"field"``: the paper's potential field alone (:func:`vsplan.planning.fast.run_path_generator`);
* ``"global"``: the sampling-based search in the pose space (:mod:`vsplan.planning.global_search`), its path
  refined by the field;
* ``"auto"`` (default): the field first; the search only when the field ends in a local minimum
  (``no_progress``), against an occluder (``occluded``) or at a joint limit (``joint_limit``). A plan the
  field finds is returned unchanged, so scenes the field solves give the same plans as ``"field"``.

A search that finds no path within its budget ends ``NO_PATH_FOUND`` (its message names the budget), never a
success. This module imports neither PyBullet nor MCAP.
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
from vsplan.planning.occlusion import OcclusionPotential
from vsplan.planning.result import PlanStatus

Strategy = Literal["field", "global", "auto"]
#: Accepted values of ``strategy``.
STRATEGIES: tuple[str, ...] = ("field", "global", "auto")
#: Field outcomes after which ``"auto"`` runs the global search.
SEARCH_AFTER = (PlanStatus.LOCAL_MINIMUM, PlanStatus.OCCLUDED, PlanStatus.JOINT_LIMIT)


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

    first = None
    if strategy != "global":
        first = field(ups0, joints)
        if strategy == "field" or first["status"] not in SEARCH_AFTER:
            return first
    search = SearchOptions() if search is None else search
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
    where = "the search path alone" if k is None else f"the field from sample {k} of the search path"
    samples = len(path["upsilon"])
    path["message"] = f"{prefix}global planner: {found.message}; {where}; goal reached in {samples} samples"
    return path
