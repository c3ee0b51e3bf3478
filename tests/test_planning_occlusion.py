"""The occlusion potential (vsplan.planning.occlusion): its force is minus its gradient, in both planners.

``V_o`` is evaluated through each planner's own image model (projection for sec. 2, Eq. (11) for sec. 3) and
the occluder's vertices in that planner's translation units (m, or d*); its central-difference gradient is
compared with ``F_o`` (relative error < 1e-6) at >= 50 random poses where some mark is within the margin
of a silhouette (else ``F_o = 0`` trivially). Measured worst relative error (h = 1e-6): 3.6e-7 (known), 5.7e-8 (planar), the O(h^2) truncation of the log barrier.
"""

import numpy as np
import pytest

from vsplan.cases import paper_case
from vsplan.geometry import make_pose
from vsplan.homography import planar_motion_from_images
from vsplan.planning.known import KnownTargetModel
from vsplan.planning.occlusion import (
    OccludedGoalError,
    OcclusionPotential,
    box_vertices,
    check_goal_visible,
    point_polygon,
)
from vsplan.planning.planar import PlanarTargetModel

CASE = paper_case()
K = CASE.intrinsics.K
MARGIN = 150.0
CLEAR = 10.0
#: A box 6 x 5 x 2 cm, 15 cm in front of the target's centre (target frame: z away from the goal camera).
OCCLUDER_oMb = make_pose(np.eye(3), [0.01, -0.02, -0.15])
BOX = box_vertices((0.06, 0.05, 0.02), OCCLUDER_oMb)


def setups():
    gX = BOX @ CASE.gMo[:3, :3].T + CASE.gMo[:3, 3]
    gP = CASE.model_points @ CASE.gMo[:3, :3].T + CASE.gMo[:3, 3]
    known = KnownTargetModel(gP, K)
    motion, _, _ = planar_motion_from_images(CASE.s_goal, CASE.s_init, K)
    planar = PlanarTargetModel(CASE.s_goal, motion.n_star, K, d_star=CASE.d_star)
    return {
        "known": (known, OcclusionPotential([gX], K, margin_px=MARGIN, clearance_px=CLEAR), 1.0),
        "planar": (
            planar,
            OcclusionPotential([gX / CASE.d_star], K, margin_px=MARGIN, clearance_px=CLEAR),
            CASE.d_star,
        ),
    }


def sample_poses(model, pot, tscale, rng, n):
    """Random Upsilon with every mark in front, outside every silhouette, and some mark within the margin."""
    out = []
    while len(out) < n:
        ups = np.concatenate((rng.normal(scale=0.08, size=3) / tscale, rng.normal(scale=0.3, size=3)))
        p, depth, _ = model.features(ups)
        if np.any(depth <= 0):
            continue
        D = pot.distances(ups, p, depth)
        if np.all(D[np.isfinite(D)] > CLEAR + 2.0) and np.any(D < CLEAR + MARGIN - 1.0):
            out.append(ups)
    return out


def potential(model, pot, ups):
    p, depth, _ = model.features(ups)
    return pot.potential(ups, p, depth)


@pytest.mark.parametrize("name", ["known", "planar"])
def test_occlusion_force_is_minus_gradient(name):
    model, pot, tscale = setups()[name]
    rng = np.random.default_rng(13)
    h = 1e-6
    worst = 0.0
    for ups in sample_poses(model, pot, tscale, rng, 50):
        p, depth, gRc = model.features(ups)
        F = pot.force(model, ups, p, depth, gRc)
        g = np.empty(6)
        for i in range(6):
            e = np.zeros(6)
            e[i] = h
            g[i] = (potential(model, pot, ups + e) - potential(model, pot, ups - e)) / (2 * h)
        assert np.linalg.norm(F) > 0
        worst = max(worst, np.linalg.norm(F + g) / np.linalg.norm(g))
    assert worst < 1e-6, worst


def test_known_and_planar_potentials_agree():
    """The same camera pose in m (known) and in d* units (planar) gives the same silhouettes and ``V_o``."""
    s = setups()
    (mk, pk, _), (mp, pp, _) = s["known"], s["planar"]
    rng = np.random.default_rng(3)
    for ups in sample_poses(mk, pk, 1.0, rng, 10):
        ups_p = np.concatenate((ups[:3] / CASE.d_star, ups[3:]))
        assert mk.features(ups)[0] == pytest.approx(mp.features(ups_p)[0], abs=1e-6)
        assert potential(mk, pk, ups) == pytest.approx(potential(mp, pp, ups_p), rel=1e-9)


def test_point_polygon_signed_distance():
    q = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    hull = np.array([0, 1, 2, 3])
    assert point_polygon(np.array([5.0, 13.0]), q, hull).distance == pytest.approx(3.0)
    assert point_polygon(np.array([13.0, 14.0]), q, hull).distance == pytest.approx(5.0)
    inner = point_polygon(np.array([5.0, 8.0]), q, hull)
    assert inner.distance == pytest.approx(-2.0)


def test_occluder_behind_the_marks_is_inactive():
    """A box behind the target plane (from the camera) cannot hide a mark: no pair is active, V_o = 0."""
    gX = box_vertices((0.3, 0.3, 0.02), make_pose(np.eye(3), [0.0, 0.0, 0.6]))
    gP = CASE.model_points @ CASE.gMo[:3, :3].T + CASE.gMo[:3, 3]
    model = KnownTargetModel(gP, K)
    pot = OcclusionPotential([gX], K, margin_px=MARGIN)
    p, depth, gRc = model.features(np.zeros(6))
    assert np.all(np.isinf(pot.distances(np.zeros(6), p, depth)))
    assert pot.potential(np.zeros(6), p, depth) == 0.0
    assert not np.any(pot.force(model, np.zeros(6), p, depth, gRc))


def test_goal_hidden_is_a_named_error():
    """A plate over mark 0 at the goal: OccludedGoalError names the mark and the occluder."""
    gP = CASE.model_points @ CASE.gMo[:3, :3].T + CASE.gMo[:3, 3]
    plate = box_vertices((0.04, 0.04, 0.0), make_pose(np.eye(3), gP[0] * 0.6))
    model = KnownTargetModel(gP, K)
    pot = OcclusionPotential([plate], K, margin_px=20.0)
    p, depth, _ = model.features(np.zeros(6))
    with pytest.raises(OccludedGoalError, match="mark 0 is hidden by occluder 0"):
        check_goal_visible(pot, p, depth)


# --- the compiled twin (vsplan.planning._occlusion_kernels) ------------------------------------------------------


def _kernel_pairs(model, pot, ups):
    """The compiled pairs at ``ups``: ``(D, NT, IE, qv, zv, ok)``."""
    from vsplan.planning import _occlusion_kernels as occk

    X, starts, clear, margin, _ = pot.kernel_data()
    p, depth, R = model.features(ups)
    n, o = len(p), len(starts) - 1
    D, NT, IE = np.empty((n, o)), np.empty((n, o, 3)), np.empty((n, o, 2), dtype=np.int64)
    qv, zv = np.empty((len(X), 2)), np.empty(len(X))
    ok = occk.pair_distances(K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.asarray(ups, dtype=float), R, p, depth, X,
                             starts, clear + margin, qv, zv, D, NT, IE)  # fmt: skip
    return D, NT, IE, qv, zv, ok


@pytest.mark.parametrize("name", ["known", "planar"])
def test_the_compiled_distances_force_and_step_rule_equal_the_reference(name):
    """At 50 random poses near the box's silhouette: the signed distances (px), ``F_o`` and the step rule of the
    compiled kernels are the reference's. Measured: distances within 6e-14 px, ``F_o`` within 2e-13 of its norm
    (the same operations in another order); the step rule agrees on all 50 x 4 candidate steps."""
    from vsplan.geometry import Lw_inverse
    from vsplan.planning import _occlusion_kernels as occk

    model, pot, tscale = setups()[name]
    X, starts, clear, margin, gain = pot.kernel_data()
    rng = np.random.default_rng(29)
    agree = 0
    for ups in sample_poses(model, pot, tscale, rng, 50):
        p, depth, R = model.features(ups)
        D, NT, IE, qv, zv, ok = _kernel_pairs(model, pot, ups)
        assert ok
        np.testing.assert_allclose(D, pot.distances(ups, p, depth), rtol=0, atol=1e-9)
        J = model.jacobian(ups, p, depth, R)
        F = np.empty(6)
        occk.occlusion_force(K[0, 0], K[1, 1], K[0, 2], K[1, 2], R, Lw_inverse(ups[3:]), J, qv, zv, D, NT, IE, clear,
                             margin, gain, F)  # fmt: skip
        F_ref = pot.force(model, ups, p, depth, R)
        assert np.linalg.norm(F_ref) > 0
        np.testing.assert_allclose(F, F_ref, rtol=0, atol=1e-11 * np.linalg.norm(F_ref))
        assert occk.min_distance(D) == pytest.approx(pot.min_distance(ups, p, depth), abs=1e-9)
        for scale in (0.002, 0.01, 0.03, 0.1):
            cand = ups + scale * rng.standard_normal(6) * np.r_[[1 / tscale] * 3, [1.0] * 3]
            pn, dn, _ = model.features(cand)
            if np.any(dn <= 0):
                continue
            Dn = _kernel_pairs(model, pot, cand)[0]
            ref = pot.step_safe(ups, p, depth, pn, dn, cand, 0.5)
            assert occk.step_safe(D, Dn, clear, margin, 0.5) == ref
            agree += 1
    assert agree >= 150


PLATE = box_vertices((0.04, 0.04, 0.0), make_pose(np.eye(3), [-0.125, -0.0645, -0.2625]))  # fig5_occluder's


def _fig5_paths(kind):
    """The field's path dictionaries (reference, compiled) on the paper case with configs/paper/fig5_occluder's
    plate."""
    from vsplan.geometry import matrix_to_rotvec
    from vsplan.planning.core import PlannerOptions, generate_path
    from vsplan.planning.fast import generate_path_fast
    from vsplan.planning.occlusion import occlusion_potential

    gX = PLATE @ CASE.gMo[:3, :3].T + CASE.gMo[:3, 3]
    if kind == "known":
        gP = CASE.model_points @ CASE.gMo[:3, :3].T + CASE.gMo[:3, 3]
        model, ups0 = KnownTargetModel(gP, K), np.r_[CASE.gMi[:3, 3], matrix_to_rotvec(CASE.gMi[:3, :3])]
    else:
        motion, _, _ = planar_motion_from_images(CASE.s_goal, CASE.s_init, K)
        model = PlanarTargetModel(CASE.s_goal, motion.n_star, K, d_star=CASE.d_star)
        ups0, gX = np.r_[motion.gtc_over_d, matrix_to_rotvec(motion.gRc)], gX / CASE.d_star
    occ = occlusion_potential([gX], K, CASE.intrinsics.image_size[0])
    args = (model, ups0, K, CASE.intrinsics.image_size, PlannerOptions())
    return generate_path(*args, occlusion=occ), generate_path_fast(*args, occlusion=occ)


@pytest.mark.parametrize("kind", ["known", "planar"])
def test_the_compiled_field_with_an_occluder_plans_the_reference_path(kind):
    """configs/paper/fig5_occluder's plate: the compiled path generator with ``F_o`` gives the reference's path.

    Both paths graze the plate's margin, where the gap alternates by ~1-2 px from sample to sample (59 / 61 px,
    measured); there the rounding of two orders of summation grows by ~10x per 10 samples until the paths part
    (measured first difference > 1e-12 px: sample 409 known, 520 planar; > 1e-9 px: 480, 539; 2297 vs 2295 and
    902 vs 902 samples). Both converge on the goal, and the samples before that agree to rounding, with their
    recorded ``F_o`` and occlusion margins.
    """
    r, f = _fig5_paths(kind)
    assert r["status"] == f["status"] == "converged"
    assert abs(len(f["upsilon"]) - len(r["upsilon"])) <= 0.01 * len(r["upsilon"])
    n = {"known": 400, "planar": 500}[kind]
    np.testing.assert_allclose(f["features"][:n], r["features"][:n], rtol=0, atol=1e-9)
    np.testing.assert_allclose(f["upsilon"][:n], r["upsilon"][:n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(f["occlusion_margin_px"][:n], r["occlusion_margin_px"][:n], rtol=0, atol=1e-9)
    scale = float(np.abs(r["force_occlusion"]).max())
    assert scale > 0
    np.testing.assert_allclose(f["force_occlusion"][:n], r["force_occlusion"][:n], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(f["features"][-1], r["features"][-1], rtol=0, atol=1e-9)
