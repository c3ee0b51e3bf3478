"""Random occluders in a projection-mode sweep (``[occluders]``, :class:`vsplan.sweep.sweep_config.OccludersSpec`).

Each occluder is a square plate put where it matters: on the line of sight of a random mark ``j`` from the
point ``c = (1 - lambda) gti`` of the straight camera path (``lambda`` = ``path_fraction``), at
``P_j + mu (c - P_j)`` (``mu`` = ``depth_fraction``), facing ``c``. A draw is kept only if no mark is within
the occlusion potential's clearance + margin of its silhouette in the desired or the initial image (else the
goal is not a minimum of the potential, or a mark is hidden from the start); up to :data:`MAX_DRAWS` draws per
occluder, after which the trial has fewer occluders (the row's ``n_occluders`` says how many).

The draws come from the trial's own stream :data:`STREAM_OCCLUDERS` (the other streams are untouched, so a
sweep with occluders sees the same scenes, calibration errors and noise as one without). During the servo,
:class:`OccludingPlant` reports a mark lost while its true centre is behind an occluder's silhouette (the
rendered no-avoidance case, ``configs/paper/fig5_occluder_no_avoidance.toml``, loses the mark one frame after
that). This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from vsplan._types import Array
from vsplan.geometry import inv_pose, matrix_to_rotvec, transform_points
from vsplan.methods import Knowledge
from vsplan.planning.occlusion import OcclusionPotential, occlusion_potential
from vsplan.plant import Observation
from vsplan.sweep.scenarios import Scenario, trial_generator

#: The occluders' random stream of a trial (after vsplan.sweep.scenarios' streams 0-4).
STREAM_OCCLUDERS = 5
#: Draws per occluder before it is given up.
MAX_DRAWS = 50


def _plate(centre: Array, normal: Array, side: float) -> Array:
    """Corners (4, 3) of a square plate of ``side`` (m) centred at ``centre``, perpendicular to ``normal``."""
    n = normal / np.linalg.norm(normal)
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(n, a)
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    h = 0.5 * side
    return np.array([centre + sx * h * x + sy * h * y for sx in (-1, 1) for sy in (-1, 1)])


def draw_occluders(cfg: Any, sc: Scenario) -> tuple[Array, ...]:
    """The trial's occluders: corners (4, 3) in the goal camera frame (m), deterministic in seed and trial."""
    spec = cfg.occluders
    rng = trial_generator(cfg.seed, sc.trial, STREAM_OCCLUDERS)
    count = spec.count.sample(rng)
    if count == 0:
        return ()
    K, width = sc.intrinsics.K, sc.intrinsics.image_size[0]
    gP = transform_points(sc.gMo, sc.model_points)
    iP = transform_points(inv_pose(sc.gMi), gP)
    opts = cfg.plan.occlusion_options()
    gti = sc.gMi[:3, 3]
    ups_i = np.concatenate((gti, matrix_to_rotvec(sc.gMi[:3, :3])))
    out: list[Array] = []
    for _ in range(count):
        for _ in range(MAX_DRAWS):
            j = int(rng.integers(len(gP)))
            lam, mu, side = spec.path_fraction.sample(rng), spec.depth_fraction.sample(rng), spec.size_mm.sample(rng)
            c = (1.0 - lam) * gti
            X = _plate(gP[j] + mu * (c - gP[j]), c - gP[j], 1e-3 * side)
            pot = occlusion_potential([X], K, width, opts["occlusion_margin_px"], 1.0, opts["occlusion_clearance_px"])
            need = pot.clearance_px + pot.margin_px
            if (pot.min_distance(np.zeros(6), sc.s_goal, gP[:, 2]) > need
                    and pot.min_distance(ups_i, sc.s_init, iP[:, 2]) > need):  # fmt: skip
                out.append(X)
                break
    return tuple(out)


def trial_occluders(cfg: Any, sc: Scenario) -> tuple[Array, ...]:
    """:func:`draw_occluders`, memoized for the last scenario (the trial and its backend both ask)."""
    if cfg.occluders.count.bounds()[1] == 0:
        return ()
    if _LAST.get("key") != (id(cfg), id(sc)):
        _LAST.update(key=(id(cfg), id(sc)), value=draw_occluders(cfg, sc), keep=(cfg, sc))
    return _LAST["value"]


_LAST: dict[str, Any] = {}


def with_occluders(kn: Knowledge, sc: Scenario, occluders: tuple[Array, ...]) -> Knowledge:
    """``kn`` told about the occluders: in the target frame (known-target planner) and the goal frame (planar)."""
    if not occluders:
        return kn
    oMg = inv_pose(sc.gMo)
    return replace(kn, occluders=tuple(transform_points(oMg, X) for X in occluders), occluders_goal=tuple(occluders))


class OccludingPlant:
    """A projection plant whose marks are lost while their measured centre is behind an occluder's silhouette
    (the measured centre is the exact projection plus the trial's pixel noise).

    Parameters
    ----------
    plant : Plant
        World = goal camera frame (:class:`vsplan.sweep.backends.ProjectionBackend`).
    occluders : tuple of ndarray, each (V, 3)
        Vertices in the world (m).
    K : ndarray, shape (3, 3)
        True intrinsics.
    """

    def __init__(self, plant: Any, occluders: tuple[Array, ...], K: Array) -> None:
        self.inner = plant
        self._pot = OcclusionPotential(list(occluders), K, margin_px=1e9)  # exact distances

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def observe(self) -> Observation:
        """The wrapped plant's measurement, with the marks hidden by an occluder reported lost."""
        obs = self.inner.observe()
        if obs.lost is not None:
            return obs
        M = self.inner.camera_pose()
        ups = np.concatenate((M[:3, 3], matrix_to_rotvec(M[:3, :3])))
        depth = self.inner.true_depths()
        D = self._pot.distances(ups, obs.features, depth)
        j, o = np.unravel_index(int(np.argmin(D)), D.shape)
        if D[j, o] <= 0:
            return Observation(
                features=obs.features, lost=f"mark {j} hidden by occluder {o} ({-D[j, o]:.1f} px behind its silhouette)"
            )
        return obs
