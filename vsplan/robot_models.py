"""The robot models vsplan knows (URDF, flange, home configuration, base placement), without any simulator.

:func:`chain_for` gives the :class:`~vsplan.kinematics.KinematicChain` of a robot by name, for the planner and
the analysis (joint limits); :mod:`vsplan.sim.robots` loads the same URDFs into PyBullet. This module imports
neither PyBullet nor MCAP (``pybullet_data`` is a data directory).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pybullet_data
from numpy.typing import ArrayLike

from vsplan.errors import InvalidInputError
from vsplan.geometry import make_pose, rotvec_to_matrix
from vsplan.kinematics import KinematicChain


def resolve_urdf(urdf_path: str | Path) -> Path:
    """Absolute path of a URDF given absolute or relative to ``pybullet_data``."""
    p = Path(urdf_path)
    if p.is_absolute():
        return p
    return Path(pybullet_data.getDataPath()) / p


def gantry6_urdf_path() -> Path:
    """Path of the packaged ``gantry6.urdf``."""
    return Path(str(resources.files("vsplan.sim") / "assets" / "gantry6.urdf"))


@dataclass(frozen=True)
class ArmSpec:
    """What vsplan knows about a robot model besides its URDF.

    Attributes
    ----------
    name : str
    urdf : str
        URDF path (relative to ``pybullet_data`` or absolute).
    flange_link : str or None
        Flange link (``None``: the last link).
    home : tuple of float or None
        A comfortable configuration (rad) the IK starts from (elbow up, wrist away from its limits).
    base_offset : tuple of float
        Default base position relative to the target (world, m) for the paper's scene: found by
        ``experiments/arm_placement.py`` so that the goal and initial camera poses are reachable with the
        largest minimum joint margin (see that script for the measured margins).
    """

    name: str
    urdf: str
    flange_link: str | None
    home: tuple[float, ...] | None
    base_offset: tuple[float, float, float]


ARMS: dict[str, ArmSpec] = {
    "xarm6": ArmSpec("xarm6", "xarm/xarm6_robot.urdf", None, (-1.7, 0.45, -1.9, 0.0, 1.6, -3.3), (0.1, 0.5, 0.0)),
    "panda": ArmSpec(
        "panda", "franka_panda/panda.urdf", "panda_link8", (-0.4, 0.6, 0.2, -1.24, 0.07, 1.79, -1.82), (-0.7, 0.1, 0.0)
    ),
}


#: Hand-eye transform ``eMc`` of the arm cases (configs/robots, the rendered sweeps, experiments/arm_placement.py):
#: a flange-mounted camera 7 cm off the flange axis, 3 cm out, turned 90 deg about the flange z axis and tilted
#: 10 deg (``rpy_deg = (-10, 0, 90)``, ``R = Rz(yaw) Ry(pitch) Rx(roll)``).
ARM_HAND_EYE = make_pose(
    rotvec_to_matrix([0.0, 0.0, np.pi / 2]) @ rotvec_to_matrix([np.deg2rad(-10.0), 0.0, 0.0]), [0.07, 0.0, 0.03]
)

#: Robot names accepted by :func:`chain_for` and :func:`vsplan.sim.robots.load_robot`.
ROBOT_NAMES = ("gantry", "gantry6", *ARMS)


def chain_for(name: str, base_pose: ArrayLike | None = None) -> KinematicChain:
    """The kinematic chain base -> flange of robot ``name`` (``"gantry"``, ``"xarm6"``, ``"panda"``)."""
    if name in ("gantry", "gantry6"):
        return KinematicChain.from_urdf(gantry6_urdf_path(), "flange", base_pose=base_pose, name="gantry6")
    if name in ARMS:
        spec = ARMS[name]
        return KinematicChain.from_urdf(resolve_urdf(spec.urdf), spec.flange_link, base_pose=base_pose, name=name)
    raise InvalidInputError(f"unknown robot {name!r}; expected one of {ROBOT_NAMES}")


__all__ = ["ARM_HAND_EYE", "ARMS", "ROBOT_NAMES", "ArmSpec", "chain_for", "gantry6_urdf_path", "resolve_urdf"]
