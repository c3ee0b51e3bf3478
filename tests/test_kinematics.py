"""The numpy URDF chain (vsplan.kinematics) against PyBullet, IK with margins, and the dynamic actuation.

PyBullet computes link poses in single precision: FK agrees to ~1.5e-7 m (measured), hence 1e-6.
"""

from __future__ import annotations

import numpy as np
import pybullet_data
import pytest

from vsplan.errors import UnreachablePoseError, URDFError
from vsplan.geometry import make_pose, pose_error, rotvec_to_matrix
from vsplan.kinematics import KinematicChain, scale_to_velocity_limits
from vsplan.sim.robots import load_robot
from vsplan.sim.world import EARTH_GRAVITY, SimWorld

BASE = make_pose(rotvec_to_matrix([0.0, 0.0, 0.7]), [0.1, -0.2, 0.05])  # rotated: PyBullet's Jacobian is in base axes


@pytest.fixture(scope="module", params=["xarm6", "panda", "gantry"])
def robot(request):
    with SimWorld() as world:
        yield load_robot(world, request.param, base_pose=BASE)


def _q(robot, rng):
    lo, hi = np.maximum(robot.lower, -3.0), np.minimum(robot.upper, 3.0)
    return rng.uniform(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo))


def test_chain_fk_and_jacobian_match_pybullet(robot):
    rng = np.random.default_rng(0)
    wRb = BASE[:3, :3]
    for _ in range(4):
        q = _q(robot, rng)
        robot.set_joint_positions(q)
        assert np.abs(robot.pybullet_flange_pose() - robot.chain.fk(q)).max() < 1e-6  # measured 1.5e-7
        Jb = robot.pybullet_jacobian()
        Jm = np.vstack([wRb @ Jb[:3], wRb @ Jb[3:]])  # PyBullet's rows are in the base axes
        assert np.abs(Jm - robot.chain.jacobian(q, "mixed")).max() < 1e-6  # measured 4e-8


def test_chain_reads_only_the_chain_to_the_flange():
    path = f"{pybullet_data.getDataPath()}/franka_panda/panda.urdf"
    chain = KinematicChain.from_urdf(path, "panda_link8")
    assert chain.joint_names == [f"panda_joint{i}" for i in range(1, 8)]  # not the fingers
    assert np.allclose(chain.tip_offset[:3, 3], [0.0, 0.0, 0.107])
    assert np.allclose(chain.max_velocity, [2.175] * 4 + [2.61] * 3)
    assert np.allclose(chain.max_effort, [87.0] * 4 + [12.0] * 3)
    with pytest.raises(URDFError, match="no link named 'nope'"):
        KinematicChain.from_urdf(path, "nope")
    with pytest.raises(URDFError, match="cannot read"):
        KinematicChain.from_urdf("/nonexistent.urdf")


@pytest.mark.parametrize("name", ["xarm6", "panda"])
def test_ik_keeps_the_margin_and_reaches_the_pose(name):
    with SimWorld() as world:
        robot = load_robot(world, name, base_pose=BASE)
        rng = np.random.default_rng(1)
        for _ in range(3):
            q_true = _q(robot, rng)
            wMe = robot.flange_pose(q_true)
            try:
                q = robot.solve_ik(wMe, margin=0.15)
            except UnreachablePoseError:
                continue  # q_true itself may be closer than 0.15 rad to a limit with no other branch
            assert robot.joint_margins(q).min() >= 0.15 - 1e-9
            dt, dr = pose_error(robot.flange_pose(q), wMe)
            assert dt < 1e-4 and dr < 1e-4


def test_velocity_scaling_keeps_direction():
    q, s = scale_to_velocity_limits(np.array([4.0, -1.0, 0.5]), np.array([2.0, 2.0, 2.0]))
    assert s == pytest.approx(0.5) and np.allclose(q, [2.0, -0.5, 0.25])
    q2, s2 = scale_to_velocity_limits(np.array([1.0, -1.0]), np.array([2.0, 2.0]))
    assert s2 == 1.0 and np.allclose(q2, [1.0, -1.0])


@pytest.mark.parametrize("name", ["xarm6", "panda"])
def test_dynamic_actuation_holds_against_gravity_lags_and_catches_up(name):
    """Velocity motors with the URDF's efforts: the arm holds still, then reaches the commanded velocity."""
    with SimWorld(gravity=EARTH_GRAVITY) as world:
        robot = load_robot(world, name, base_pose=BASE, actuation="dynamic")
        from vsplan.sim.robots import ARMS

        q0 = np.asarray(ARMS[name].home)
        robot.set_joint_positions(q0)
        q, _, hit = robot.step_joint_velocities(np.zeros(robot.n_dof), 0.2)
        assert hit is None and np.abs(q - q0).max() < 5e-4  # measured <= 1.2e-4 rad of sag in 0.2 s
        qdot = np.full(robot.n_dof, 1.5)  # rad/s, within every velocity limit
        _, v1, _ = robot.step_joint_velocities(qdot, 0.01)
        # effort-limited acceleration: over the first 10 ms the shoulder joints lag (measured: mean velocity
        # 0.16 rad/s on the xArm6's joint 2, -0.37 on the Panda's joint 3, dragged by the others)
        assert np.min(v1 / qdot) < 0.5
        vs = [robot.step_joint_velocities(qdot, 0.01)[1] for _ in range(40)]
        # the drive's position loop catches up (measured peak 2.4 rad/s on the xArm6's joint 2 at 70 ms), then
        # the joints run at the command (measured |v - qdot| < 2e-3 rad/s after 0.3 s)
        assert np.abs(vs[-1] - qdot).max() < 0.02
        assert max(np.abs(v).max() for v in vs) <= robot.max_velocity.max() + 1e-6  # URDF limit (maxJointVelocity)
        assert world.time_step <= 1.0 / 240.0 + 1e-12
