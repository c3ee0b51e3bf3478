"""PyBullet eye-in-hand simulation: world, robots, target, rendering, the BulletPlant and the paper scene."""

from vsplan.errors import InvalidTargetError
from vsplan.sim.pbutil import quiet_native_output

with quiet_native_output():  # pybullet prints its build time on stderr when first imported
    import pybullet  # noqa: F401

from vsplan.sim.bullet_plant import BulletPlant, NoiseSettings  # noqa: E402
from vsplan.sim.rendering import Lighting, Renderer, opengl_projection_matrix, optical_to_opengl
from vsplan.sim.robots import Robot, UnreachablePoseError, load_gantry6, load_robot, load_xarm6
from vsplan.sim.scene import PaperScene, build_paper_scene, look_at, paper_camera_poses
from vsplan.sim.target import PlanarTarget, square_marks
from vsplan.sim.world import SimWorld

__all__ = [
    "BulletPlant",
    "InvalidTargetError",
    "Lighting",
    "NoiseSettings",
    "PaperScene",
    "PlanarTarget",
    "Renderer",
    "Robot",
    "SimWorld",
    "UnreachablePoseError",
    "build_paper_scene",
    "load_gantry6",
    "load_robot",
    "load_xarm6",
    "look_at",
    "opengl_projection_matrix",
    "optical_to_opengl",
    "paper_camera_poses",
    "square_marks",
]
