"""Robots: Jacobian vs finite differences, IK round trips, limits, the gantry's wrist singularity.

PyBullet returns link poses in single precision (~1e-7 m), so finite differences use a step of 1e-3
(rad or m) with central differences: truncation ~1e-6, rounding ~1e-4, tolerance 1e-3 on entries of
order 0.1-1. (A Jacobian taken at the wrong point of the xArm6 flange - its centre of mass, 1 cm off -
errs by ~9e-3.)
"""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.errors import NotRigidError
from vsplan.geometry import inv_pose, make_pose, matrix_to_rotvec, pose_error, twist_transform
from vsplan.sim.robots import Robot, UnreachablePoseError, load_gantry6, load_xarm6
from vsplan.sim.world import SimWorld

FD_STEP = 1e-3
FD_TOL = 1e-3


@pytest.fixture(scope="module")
def robots():
    with SimWorld() as world:
        gantry = load_gantry6(world, base_pose=make_pose(np.eye(3), [-0.15, 0.275, 0.0]))
        xarm = load_xarm6(world, base_pose=make_pose(np.eye(3), [2.0, 0.0, 0.0]))
        yield {"gantry": gantry, "xarm6": xarm}


def _random_q(robot: Robot, rng: np.random.Generator) -> np.ndarray:
    lo = np.maximum(robot.lower, -2.0)
    hi = np.minimum(robot.upper, 2.0)
    return rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo))


def _log_small(D: np.ndarray) -> np.ndarray:
    """(translation, u theta) of a near-identity pose: the screw times the step, to first order."""
    return np.concatenate([D[:3, 3], matrix_to_rotvec(D[:3, :3])])


def _fd_jacobian(robot: Robot, q: np.ndarray, frame: str) -> np.ndarray:
    M = robot.flange_pose(q)
    J = np.zeros((6, robot.n_dof))
    for i in range(robot.n_dof):
        dq = np.zeros(robot.n_dof)
        dq[i] = FD_STEP
        Mp, Mm = robot.flange_pose(q + dq), robot.flange_pose(q - dq)
        if frame == "flange":  # M(q + dq) = M exp([eT] dq)
            J[:, i] = (_log_small(inv_pose(M) @ Mp) - _log_small(inv_pose(M) @ Mm)) / (2 * FD_STEP)
        elif frame == "world":  # M(q + dq) = exp([wT] dq) M
            J[:, i] = (_log_small(Mp @ inv_pose(M)) - _log_small(Mm @ inv_pose(M))) / (2 * FD_STEP)
        else:  # mixed: velocity of the flange origin and angular velocity, both in world axes
            J[:3, i] = (Mp[:3, 3] - Mm[:3, 3]) / (2 * FD_STEP)
            J[3:, i] = (_log_small(Mp @ inv_pose(M))[3:] - _log_small(Mm @ inv_pose(M))[3:]) / (2 * FD_STEP)
    return J


@pytest.mark.parametrize("name", ["gantry", "xarm6"])
@pytest.mark.parametrize("frame", ["flange", "world", "mixed"])
def test_jacobian_matches_finite_differences(robots, name, frame):
    robot = robots[name]
    rng = np.random.default_rng(3)
    for _ in range(3):
        q = _random_q(robot, rng)
        robot.set_joint_positions(q)
        J = robot.jacobian(frame=frame)
        assert J.shape == (6, robot.n_dof)
        assert np.abs(J - _fd_jacobian(robot, q, frame)).max() < FD_TOL
        assert np.allclose(robot.joint_positions(), q)  # evaluating at other q's restored the state


def test_jacobian_frames_are_related_by_twist_transform(robots):
    robot = robots["xarm6"]
    q = _random_q(robot, np.random.default_rng(5))
    wMe = robot.flange_pose(q)
    assert np.allclose(robot.jacobian(q, frame="world"), twist_transform(wMe) @ robot.jacobian(q, frame="flange"))


@pytest.mark.parametrize("name", ["gantry", "xarm6"])
def test_ik_round_trip(robots, name):
    robot = robots[name]
    rng = np.random.default_rng(11)
    q_before = robot.joint_positions()
    for _ in range(4):
        q_true = _random_q(robot, rng)
        wMe = robot.flange_pose(q_true)
        q = robot.solve_ik(wMe, q0=np.clip(q_true + rng.normal(0, 0.3, robot.n_dof), robot.lower, robot.upper))
        assert robot.within_limits(q)
        dt, dr = pose_error(robot.flange_pose(q), wMe)
        assert dt < 1e-4 and dr < 1e-4
    assert np.allclose(robot.joint_positions(), q_before)  # solve_ik leaves the robot where it was


def test_unreachable_pose_is_refused_with_the_pose_named(robots):
    gantry = robots["gantry"]
    far = make_pose(np.eye(3), [5.0, 0.0, 0.5])
    with pytest.raises(UnreachablePoseError, match=r"wMe=\[t=\[5\.0, 0\.0, 0\.5\]"):
        gantry.solve_ik(far, n_random_starts=2)
    # inside the x-y range but below the z travel (wrist centre at 0.2 m at the lowest)
    low = make_pose(np.diag([1.0, -1.0, -1.0]), [-0.15, 0.275, 0.02])
    with pytest.raises(UnreachablePoseError):
        gantry.solve_ik(low, n_random_starts=2)
    with pytest.raises(NotRigidError):
        gantry.solve_ik(np.diag([2.0, 1.0, 1.0, 1.0]))


def test_gantry_wrist_singularity_is_looking_horizontally(robots):
    """Singular only when the flange z axis is parallel to the wrist_1 axis (x), q5 = +-90 deg."""
    gantry = robots["gantry"]
    q = np.array([0.0, 0.0, -0.3, 0.3, 0.0, 0.5])
    assert np.allclose(gantry.flange_pose(q)[:3, 2], [0.0, np.sin(0.3), -np.cos(0.3)], atol=1e-6)
    sv_down = np.linalg.svd(gantry.jacobian(q, frame="flange"), compute_uv=False)
    q_sing = q.copy()
    q_sing[4] = np.pi / 2
    z_axis = gantry.flange_pose(q_sing)[:3, 2]
    sv_sing = np.linalg.svd(gantry.jacobian(q_sing, frame="flange"), compute_uv=False)
    assert abs(abs(z_axis[0]) - 1.0) < 1e-6  # looking horizontally along x
    assert sv_down.min() > 0.5 and sv_sing.min() < 1e-5


def test_velocity_scaling_and_position_limits(robots):
    gantry = robots["gantry"]
    q0 = np.array([0.0, 0.0, 0.35, 0.0, 0.0, 0.0])
    gantry.set_joint_positions(q0)
    qdot = np.array([0.1, 0.0, 1.0, 0.0, 0.0, 4.0])
    scaled, sat = gantry.scale_to_velocity_limits(qdot)
    assert sat and np.all(np.abs(scaled) <= gantry.max_velocity + 1e-12)
    assert np.allclose(scaled / np.linalg.norm(scaled), qdot / np.linalg.norm(qdot))
    same, sat2 = gantry.scale_to_velocity_limits(0.5 * gantry.max_velocity)
    assert not sat2 and np.allclose(same, 0.5 * gantry.max_velocity)
    q, qd, hit = gantry.step_joint_velocities(scaled, 0.5)  # z: 0.35 + 0.5 * 0.5 > 0.4
    assert hit == "joint 'z' at upper limit 0.4 m"
    assert q[2] == pytest.approx(0.4) and qd[2] == pytest.approx(0.1)
    assert np.allclose(gantry.joint_state()[0], q)
    q2, _, hit2 = gantry.step_joint_velocities(np.zeros(6), 0.1)
    assert hit2 is None and np.allclose(q2, q)


def test_bad_robot_inputs(robots):
    gantry = robots["gantry"]
    with pytest.raises(ValueError, match="6 finite values"):
        gantry.set_joint_positions([0.0, 1.0])
    with SimWorld() as world, pytest.raises(NotRigidError):
        load_gantry6(world, base_pose=np.ones((4, 4)))


@pytest.mark.parametrize("name", ["xarm6", "panda"])
def test_a_dynamic_run_after_a_reset_repeats_exactly(name):
    """A reset restores the whole state, so a run does not depend on the runs before it on the same robot.

    Measured before the fingers were reset too: the Panda's fingers crept 1.7e-4 m per run, the arm's joints
    differed by 1.2e-7 rad at the first frame of the next run and a sweep trial (broad_targets_rendered_panda,
    trial 10, planned_planar) ended feature_lost after planned_known but converged on its own.
    """
    from vsplan.sim.robots import load_robot

    with SimWorld(gravity=(0.0, 0.0, -9.81)) as world:
        rob = load_robot(world, name, actuation="dynamic")
        q0 = np.asarray(rob.chain.lower + rob.chain.upper) / 2
        qdot = np.linspace(-0.4, 0.4, rob.n_dof)

        def run() -> np.ndarray:
            rob.set_joint_positions(q0)
            return np.array([rob.step_joint_velocities(qdot * (1.0 if k < 25 else -0.5), 0.04)[0] for k in range(40)])

        first = run()
        assert np.abs(first[-1] - q0).max() > 0.1  # the arm moved (measured 0.279 rad on both)
        assert np.array_equal(run(), first) and np.array_equal(run(), first)
