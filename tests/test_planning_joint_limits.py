"""Joint limits in the plan (T-RA 2002 sequel): finite-difference checks of the potential, the map and the force.

Every check is a central difference with step h in double precision (numpy kinematics, no simulator):
truncation O(h^2) times the third derivative; the tolerances are ~10x the measured errors quoted per test.
"""

from __future__ import annotations

import numpy as np
import pybullet_data
import pytest

from vsplan.errors import InvalidInputError
from vsplan.geometry import inv_pose, make_pose, matrix_to_rotvec
from vsplan.kinematics import KinematicChain
from vsplan.planning.joint_limits import (
    ArmPlanningModel,
    JointLimitPotential,
    camera_pose_of,
    camera_screw_matrix,
    null_space_avoidance,
)

DATA = pybullet_data.getDataPath()
EMC = make_pose(
    np.array([[0.0, -1.0, 0.0], [0.98480775, 0.0, 0.17364818], [-0.17364818, 0.0, 0.98480775]]), [0.07, 0.0, 0.03]
)


def _chain(name: str) -> KinematicChain:
    if name == "xarm6":
        return KinematicChain.from_urdf(
            f"{DATA}/xarm/xarm6_robot.urdf", base_pose=make_pose(np.eye(3), [-0.2, 0.35, 0])
        )
    return KinematicChain.from_urdf(
        f"{DATA}/franka_panda/panda.urdf", "panda_link8", base_pose=make_pose(np.eye(3), [-0.2, 0.35, 0])
    )


def _near_limits(chain: KinematicChain, rng: np.random.Generator) -> np.ndarray:
    """A configuration with every joint inside its active zone (beta = 0.1 range), 0.3-0.9 beta from a limit."""
    beta = 0.1 * (chain.upper - chain.lower)
    d = rng.uniform(0.3, 0.9, chain.n_dof) * beta
    low = rng.random(chain.n_dof) < 0.5
    return np.where(low, chain.lower + d, chain.upper - d)


def test_potential_zero_in_the_middle_infinite_at_the_limits():
    pot = JointLimitPotential(np.array([-1.0, 0.0]), np.array([1.0, 2.0]), 0.1)
    assert pot.potential([0.0, 1.0]) == 0.0 and not np.any(pot.gradient([0.0, 1.0]))
    assert pot.potential([0.79, 1.0]) == 0.0  # beta = 0.2: 0.21 from the limit is outside the zone
    assert pot.potential([0.81, 1.0]) > 0.0
    assert pot.potential([1.0, 1.0]) == np.inf and pot.potential([0.0, -0.1]) == np.inf
    # continuous with its gradient at the zone's edge: V and grad V -> 0 as d -> beta
    assert pot.potential([0.8 + 1e-9, 1.0]) < 1e-15
    assert abs(pot.gradient([0.8 + 1e-9, 1.0])[0]) < 1e-6
    # repels from the nearest limit: pushes q down near the upper limit, up near the lower one
    assert pot.gradient([0.9, 0.1])[0] > 0 and pot.gradient([0.9, 0.1])[1] < 0
    with pytest.raises(InvalidInputError, match="zone_fraction"):
        JointLimitPotential(np.zeros(2), np.ones(2), 0.6)
    with pytest.raises(InvalidInputError, match="lower < upper"):
        JointLimitPotential(np.ones(2), np.zeros(2))


@pytest.mark.parametrize("name", ["xarm6", "panda"])
def test_potential_gradient_matches_finite_differences(name):
    chain = _chain(name)
    pot = JointLimitPotential(chain.lower, chain.upper)
    rng = np.random.default_rng(0)
    h = 1e-6
    for _ in range(5):
        q = _near_limits(chain, rng)
        g = pot.gradient(q)
        fd = np.array([(pot.potential(q + h * e) - pot.potential(q - h * e)) / (2 * h) for e in np.eye(chain.n_dof)])
        # measured relative error ~1e-8 (|g| up to ~1e3)
        assert np.allclose(g, fd, rtol=1e-5, atol=1e-6)


def test_camera_screw_matrix_is_the_derivative_of_the_camera_pose():
    rng = np.random.default_rng(1)
    h = 1e-6
    for s in (1.0, 0.4):
        for _ in range(3):
            ups = np.concatenate([rng.normal(0, 0.3, 3), rng.normal(0, 1.0, 3)])
            M = camera_screw_matrix(ups, s)
            for i in range(6):
                e = np.eye(6)[i]
                A = inv_pose(camera_pose_of(ups, s)) @ camera_pose_of(ups + h * e, s)
                B = inv_pose(camera_pose_of(ups, s)) @ camera_pose_of(ups - h * e, s)
                fd = (
                    np.concatenate([A[:3, 3], matrix_to_rotvec(A[:3, :3])])
                    - np.concatenate([B[:3, 3], matrix_to_rotvec(B[:3, :3])])
                ) / (2 * h)
                assert np.allclose(M[:, i], fd, atol=1e-7)  # measured ~1e-10


def _model(name: str, rng: np.random.Generator, null_gain: float = 0.0) -> tuple[ArmPlanningModel, np.ndarray]:
    chain = _chain(name)
    q = _near_limits(chain, rng)
    ups = np.concatenate([rng.normal(0, 0.2, 3), rng.normal(0, 0.8, 3)])
    return ArmPlanningModel(chain, EMC, q, ups, translation_scale=0.4, gain=1.0, null_gain=null_gain), ups


@pytest.mark.parametrize("name", ["xarm6", "panda"])
def test_joint_limit_force_is_minus_the_gradient_of_v_of_q_of_upsilon(name):
    """F_q = -d V_q(q(Upsilon)) / d Upsilon with q(Upsilon) the (minimum-norm) Newton IK from the current q."""
    rng = np.random.default_rng(2)
    h = 1e-6
    for _ in range(4):
        model, ups = _model(name, rng)
        q0 = model.q_init
        assert np.allclose(model.track(ups, q0), q0, atol=1e-9)  # q_init is the joints at Upsilon_0
        F = model.force(ups, q0)
        assert np.any(F)
        fd = np.empty(6)
        for i in range(6):
            e = np.eye(6)[i]
            vp = model.potential.potential(model.track(ups + h * e, q0, iterations=6))
            vm = model.potential.potential(model.track(ups - h * e, q0, iterations=6))
            fd[i] = -(vp - vm) / (2 * h)
        # measured: relative error ~1e-7 (|F| ~ 10-1e3)
        assert np.allclose(F, fd, rtol=1e-4, atol=1e-4 * np.abs(F).max())


def test_tracked_joints_put_the_flange_on_the_planned_pose_and_redundancy_descends_v():
    rng = np.random.default_rng(3)
    model, ups = _model("panda", rng, null_gain=1.0)
    q = model.q_init
    dU = -0.002 * ups / np.linalg.norm(ups)
    v0 = model.potential.potential(q)
    for _ in range(20):
        ups = ups + dU
        q = model.track(ups, q)
        D = inv_pose(model.chain.fk(q)) @ model.flange_pose(ups)
        assert np.linalg.norm(D[:3, 3]) < 1e-9 and np.linalg.norm(matrix_to_rotvec(D[:3, :3])) < 1e-9
    # the null-space motion lowers V_q although the task itself does not ask for it (measured 0.6x)
    base, _ = _model("panda", np.random.default_rng(3), null_gain=0.0)
    qb = base.q_init
    ub = ups - 20 * dU
    for _ in range(20):
        ub = ub + dU
        qb = base.track(ub, qb)
    assert model.potential.potential(q) < base.potential.potential(qb)
    assert model.potential.potential(q) < 10 * v0


def test_null_space_motion_does_not_move_the_flange():
    chain = _chain("panda")
    q = _near_limits(chain, np.random.default_rng(4))
    J = chain.jacobian(q, "flange")
    z = null_space_avoidance(J, JointLimitPotential(chain.lower, chain.upper).gradient(q), 1.0)
    assert np.linalg.norm(z) > 1e-3 and np.linalg.norm(J @ z) < 1e-10 * np.linalg.norm(z) + 1e-12
    assert np.allclose(null_space_avoidance(_chain("xarm6").jacobian(q[:6], "flange"), np.ones(6), 1.0), 0, atol=1e-9)


@pytest.mark.parametrize("name", ["xarm6", "panda"])
def test_compiled_kernels_match_the_numpy_reference(name):
    from vsplan.planning import _joint_limit_kernels as jk
    from vsplan.planning.joint_limits import TRACK_DAMPING, TRACK_MAX_STEP

    rng = np.random.default_rng(5)
    for _ in range(3):
        model, ups = _model(name, rng, null_gain=1.0)
        (O, A, rev, tip, base, lo, hi, beta, s, wMg, cMe, eVc, gain, ng, ns) = model.kernel_data()
        q = model.q_init
        T = np.empty((4, 4))
        Jm = np.empty((6, model.chain.n_dof))
        jk.chain_fk_jacobian(O, A, rev, tip, base, q, T, Jm)
        assert np.allclose(T, model.chain.fk(q), atol=1e-12)
        assert np.allclose(Jm, model.chain.jacobian(q, "mixed"), atol=1e-12)
        F = np.empty(6)
        assert jk.force(O, A, rev, tip, base, lo, hi, beta, ups, s, eVc, q, gain, F)
        assert np.allclose(F, model.force(ups, q), rtol=1e-9, atol=1e-9 * np.abs(F).max())
        u2 = ups + 0.003 * rng.normal(size=6)
        qk = np.empty_like(q)
        jk.track(O, A, rev, tip, base, lo, hi, beta, u2, s, wMg, cMe, q, 3, TRACK_DAMPING, TRACK_MAX_STEP, ng, ns, qk)
        assert np.allclose(qk, model.track(u2, q), atol=1e-10)


@pytest.fixture(scope="module")
def joint_limits_case():
    """configs/robots/xarm6_joint_limits.toml's geometry, exact projections (no simulator)."""
    from vsplan.camera import project_points
    from vsplan.geometry import transform_points
    from vsplan.robot_models import ARM_HAND_EYE, ARMS, chain_for
    from vsplan.sim.scene import paper_camera_poses
    from vsplan.sim.target import square_marks

    wMo, wMg, wMi = paper_camera_poses()
    oP = square_marks(0.15)
    K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
    s_i = project_points(transform_points(inv_pose(wMi) @ wMo, oP), K)[0]
    s_g = project_points(transform_points(inv_pose(wMg) @ wMo, oP), K)[0]
    chain = chain_for("xarm6", make_pose(np.eye(3), [-0.5, 0.1, 0.15]))
    cMe = inv_pose(ARM_HAND_EYE)
    q_goal = chain.ik(wMg @ cMe, q0=np.asarray(ARMS["xarm6"].home), margin=0.15)
    q_init = chain.ik_continuation(wMi @ cMe, q_goal, margin=0.15)
    return oP, s_i, s_g, K, chain, q_init


def test_the_joint_limit_potential_keeps_the_plan_inside_the_limits(joint_limits_case):
    from vsplan.planning import PlanStatus, plan_known_target
    from vsplan.planning.joint_limits import JointLimitSettings
    from vsplan.robot_models import ARM_HAND_EYE

    oP, s_i, s_g, K, chain, q_init = joint_limits_case
    plans = {}
    for impl in ("fast", "reference"):
        for gain in (0.0, 1.0):
            js = JointLimitSettings(chain, ARM_HAND_EYE, q_init, gain=gain)
            plans[impl, gain] = plan_known_target(oP, s_i, s_g, K, (640, 480), alpha=50, implementation=impl, joints=js,
                                                  strategy="field")  # fmt: skip
    # without the potential the planned path drives joint 3 (elbow) into its upper limit: a named failure
    off = plans["fast", 0.0]
    assert off.status == PlanStatus.JOINT_LIMIT and "joints inside their limits" in off.message
    assert off.min_joint_limit_margin < 0.01  # measured 1e-4: the step rule stops it at the limit
    # with it the plan reaches the goal with every joint >= 0.3 rad inside (measured 0.403) and the image kept
    on = plans["fast", 1.0]
    assert on.converged and on.min_joint_limit_margin > 0.3 and on.margin_px.min() > 0
    assert np.abs(on.force_joint_limit).max() > 0
    # the compiled kernel and the reference agree
    for gain in (0.0, 1.0):
        f, r = plans["fast", gain], plans["reference", gain]
        assert f.status == r.status and f.steps == r.steps
        assert np.allclose(f.joint_positions, r.joint_positions, atol=1e-8)
        assert np.allclose(f.upsilon, r.upsilon, atol=1e-10)


def test_the_global_planner_keeps_the_joints_inside_where_the_field_reaches_a_limit(joint_limits_case):
    """Without the joint-limit potential the field ends JOINT_LIMIT on this scene (above); strategy "auto" then
    searches the pose space with the joints tracked along every edge and finds a plan whose joints stay inside
    their limits all along."""
    from vsplan.planning import PlanStatus, plan_known_target
    from vsplan.planning.joint_limits import JointLimitSettings, planned_joints
    from vsplan.robot_models import ARM_HAND_EYE

    oP, s_i, s_g, K, chain, q_init = joint_limits_case
    js = JointLimitSettings(chain, ARM_HAND_EYE, q_init, gain=0.0)
    plan = plan_known_target(oP, s_i, s_g, K, (640, 480), alpha=50, joints=js, rng=np.random.default_rng(0))
    assert plan.status == PlanStatus.CONVERGED, plan.message
    assert plan.message.startswith("field: joint_limit")
    assert plan.min_joint_limit_margin > 0
    # the joints re-tracked from the start along the planned poses stay inside too
    Q = planned_joints(js.model(plan.upsilon[0], 1.0), plan.upsilon)
    margins = js.model(plan.upsilon[0], 1.0).potential.margins(Q)
    assert margins.min() > 0, margins.min()
