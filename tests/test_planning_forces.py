"""The planner's forces are minus the gradient of its potentials (Eq. 2, 3, 9, 10), by central differences.

For both planners and both barriers (Eq. 3 as printed, ``"paper"``, and its C2 variant, ``"smooth"``), with the
per-point influence distances of the goal rule (``influence_distances``), the total potential
``V(Upsilon) = a/2 ||Upsilon||^2 + b V_r(s(Upsilon))`` is evaluated through the planner's own image model
(projection of the model for sec. 2, Eq. (11) for sec. 3), and its central-difference gradient is compared with
``F_a + F_r`` (relative error < 1e-6) at >= 50 random poses. The influence distance is set so that the barrier
is active at every sampled pose (else F_r = 0 trivially), and poses are kept >= 10 px inside the image so the
O(h^2) truncation error of the log barrier is small. With a clearance (the disk marks' image radius, the
limits of Eq. 3 moved inwards) the same holds: the clearance is a constant of the plan.
"""

import numpy as np
import pytest

from vsplan.cases import paper_case
from vsplan.geometry import matrix_to_rotvec, rotvec_to_matrix
from vsplan.homography import planar_motion_from_images
from vsplan.planning.core import repulsive_force
from vsplan.planning.known import KnownTargetModel
from vsplan.planning.planar import PlanarTargetModel
from vsplan.planning.potentials import (
    ImageLimits,
    attractive_force,
    attractive_potential,
    in_influence_region,
    influence_distances,
    repulsive_gradient_s,
    repulsive_potential,
    smooth_barrier_term,
)

CASE = paper_case()
K = CASE.intrinsics.K
SIZE = CASE.intrinsics.image_size


def models():
    gP = CASE.model_points @ CASE.gMo[:3, :3].T + CASE.gMo[:3, 3]
    known = KnownTargetModel(gP, K)
    motion, _, _ = planar_motion_from_images(CASE.s_goal, CASE.s_init, K)
    planar = PlanarTargetModel(CASE.s_goal, motion.n_star, K, d_star=0.37)
    return {"known": (known, 1.0), "planar": (planar, CASE.d_star)}


def goal_alphas(model, lim):
    """The goal rule's per-point, per-edge influence distances for the model's desired image (N, 4)."""
    pg = model.features(np.zeros(6))[0]
    return influence_distances(pg[:, 0] - K[0, 2], pg[:, 1] - K[1, 2], lim, 0.5)


def sample_poses(model, tscale, rng, lim, n, alpha_je=None):
    """Random Upsilon whose image keeps every point >= 10 px inside and inside the barrier's region C."""
    out = []
    while len(out) < n:
        ups = np.concatenate((rng.normal(scale=0.12, size=3) / tscale, rng.normal(scale=0.4, size=3)))
        p, depth, _ = model.features(ups)
        if np.any(depth <= 0):
            continue
        uc, vc = p[:, 0] - K[0, 2], p[:, 1] - K[1, 2]
        m = lim.margin(uc, vc)
        if m.min() >= 10 and in_influence_region(uc, vc, lim, alpha_je) and m.min() <= lim.alpha - 1:
            out.append(ups)
    return out


def total_potential(model, ups, lim, a, b, alpha_je=None, barrier="smooth"):
    p, _, _ = model.features(ups)
    return attractive_potential(ups, a) + b * repulsive_potential(
        p[:, 0] - K[0, 2], p[:, 1] - K[1, 2], lim, alpha_je, barrier
    )


@pytest.mark.parametrize("clearance", [0.0, 20.0])
@pytest.mark.parametrize("barrier", ["smooth", "paper"])
@pytest.mark.parametrize("name", ["known", "planar"])
@pytest.mark.parametrize("alpha", [60.0, 200.0])
def test_total_force_is_minus_gradient(name, alpha, barrier, clearance):
    model, tscale = models()[name]
    lim = ImageLimits.from_intrinsics(K, SIZE, alpha, clearance)
    alpha_je = goal_alphas(model, lim)
    rng = np.random.default_rng(7 if name == "known" else 8)
    a, b = 0.7, 1.3
    worst = 0.0
    poses = sample_poses(model, tscale, rng, lim, 50, alpha_je)
    for ups in poses:
        p, depth, R = model.features(ups)
        F = attractive_force(ups, a) + b * repulsive_force(model, ups, p, depth, R, K, lim, alpha_je, barrier)
        grad = np.zeros(6)
        for i in range(6):
            h = 1e-6 * max(1.0, abs(ups[i]))
            e = np.zeros(6)
            e[i] = h
            grad[i] = (
                total_potential(model, ups + e, lim, a, b, alpha_je, barrier)
                - total_potential(model, ups - e, lim, a, b, alpha_je, barrier)
            ) / (2 * h)
        rel = np.linalg.norm(F + grad) / np.linalg.norm(F)
        worst = max(worst, rel)
    print(
        f"{name} {barrier} alpha={alpha} clearance={clearance}: worst relative error over {len(poses)} poses = "
        f"{worst:.2e}"
    )
    assert worst < 1e-6


@pytest.mark.parametrize("barrier", ["smooth", "paper"])
@pytest.mark.parametrize("name", ["known", "planar"])
def test_repulsive_force_alone_is_minus_gradient_of_barrier(name, barrier):
    model, tscale = models()[name]
    lim = ImageLimits.from_intrinsics(K, SIZE, 80.0)
    alpha_je = goal_alphas(model, lim)
    rng = np.random.default_rng(11)
    for ups in sample_poses(model, tscale, rng, lim, 50, alpha_je):
        p, depth, R = model.features(ups)
        Fr = repulsive_force(model, ups, p, depth, R, K, lim, alpha_je, barrier)
        g = np.zeros(6)
        for i in range(6):
            e = np.zeros(6)
            e[i] = 1e-6
            g[i] = (
                total_potential(model, ups + e, lim, 1e-300, 1, alpha_je, barrier)
                - total_potential(model, ups - e, lim, 1e-300, 1, alpha_je, barrier)
            ) / 2e-6
        assert np.linalg.norm(Fr + g) / np.linalg.norm(Fr) < 1e-6


@pytest.mark.parametrize("name", ["known", "planar"])
def test_model_jacobian_is_ds_dupsilon(name):
    """ds/dUpsilon = L M_Upsilon (sec. 2; Eq. 9-10) against central differences of the model's features."""
    model, tscale = models()[name]
    rng = np.random.default_rng(3)
    lim = ImageLimits.from_intrinsics(K, SIZE, 1e4)
    for ups in sample_poses(model, tscale, rng, lim, 50):
        p, depth, R = model.features(ups)
        J = model.jacobian(ups, p, depth, R)
        Jfd = np.zeros_like(J)
        for i in range(6):
            e = np.zeros(6)
            e[i] = 1e-6
            Jfd[:, i] = ((model.features(ups + e)[0] - model.features(ups - e)[0]) / 2e-6).reshape(-1)
        np.testing.assert_allclose(J, Jfd, rtol=1e-6, atol=1e-6 * np.abs(Jfd).max())


def test_attractive_force_is_eq2():
    ups = np.arange(6.0)
    np.testing.assert_allclose(attractive_force(ups, 2.0), -2.0 * ups)
    assert attractive_potential(ups, 2.0) == pytest.approx(ups @ ups)


@pytest.mark.parametrize("barrier", ["smooth", "paper"])
def test_barrier_is_zero_outside_C_and_infinite_outside_image(barrier):
    lim = ImageLimits.from_intrinsics(K, SIZE, 30.0)
    centre = np.array([0.0, 10.0, -20.0, 5.0])
    assert repulsive_potential(centre, centre, lim, barrier=barrier) == 0.0
    assert repulsive_potential(np.array([0.0, 0, 0, 325]), centre, lim, barrier=barrier) == float("inf")
    near = np.array([0.0, 0, 0, 300])  # 20 px from the right edge
    assert 0 < repulsive_potential(near, centre, lim, barrier=barrier) < np.inf


def test_smooth_barrier_term_is_c2_at_the_edge_of_its_band():
    """phi, phi' and phi'' vanish at d = alpha (C2), phi' is the FD derivative of phi, phi' ~ -1/d at the edge."""
    alpha = 40.0
    h = 1e-4
    d = np.array([alpha - h, alpha, alpha + h])
    phi, dphi = smooth_barrier_term(d, alpha)
    # Just inside the band: phi = (h/alpha)^3 / 3 + O(h^4), phi' = -(h/alpha)^2 / d, phi'' -> 0.
    assert phi[1] == 0.0 and phi[2] == 0.0 and dphi[1] == 0.0 and dphi[2] == 0.0
    assert 0 < phi[0] < (h / alpha) ** 3
    assert -dphi[0] < 2 * (h / alpha) ** 2 / alpha
    d2 = (smooth_barrier_term(alpha - 2 * h, alpha)[1] - dphi[0]) / -h  # phi'' just inside
    assert abs(d2) < 1e-5  # ~ 2 h / alpha^3 = 3e-9; the rule is phi'' -> 0, not a jump
    rng = np.random.default_rng(4)
    for x in rng.uniform(0.05, 0.999, 50):
        dd = x * alpha
        fd = (smooth_barrier_term(dd + 1e-6, alpha)[0] - smooth_barrier_term(dd - 1e-6, alpha)[0]) / 2e-6
        assert abs(fd - smooth_barrier_term(dd, alpha)[1]) <= 1e-6 * max(1.0, abs(fd))
    # Close to the edge it is Eq. (3)'s log barrier: phi' * d -> -1.
    assert smooth_barrier_term(1e-3, alpha)[1] * 1e-3 == pytest.approx(-1.0, rel=1e-4)


@pytest.mark.parametrize("barrier", ["smooth", "paper"])
def test_barrier_vanishes_at_any_goal_inside_the_image(barrier):
    """The goal rule: with alpha_je = min(alpha, 0.5 d*_je), V_r(s*) = 0 and grad V_r(s*) = 0 for any s*.

    Desired points drawn anywhere inside the image, down to 0.5 px from an edge, with alpha up to 200 px.
    """
    lim = ImageLimits.from_intrinsics(K, SIZE, 200.0)
    rng = np.random.default_rng(21)
    for _ in range(200):
        u = rng.uniform(lim.u_m + 0.5, lim.u_M - 0.5, 4)
        v = rng.uniform(lim.v_m + 0.5, lim.v_M - 0.5, 4)
        u[0] = lim.u_M - rng.uniform(0.5, 5.0)  # one point always close to an edge
        a_je = influence_distances(u, v, lim, 0.5)
        assert repulsive_potential(u, v, lim, a_je, barrier) == 0.0
        assert not np.any(repulsive_gradient_s(u, v, lim, a_je, barrier))
        # ... while the same desired image with one alpha for all puts the goal inside the barrier.
        assert repulsive_potential(u, v, lim, None, barrier) > 0.0


def test_upsilon_round_trip():
    tu = np.array([0.3, -1.0, 2.0])
    np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(tu)), tu)
