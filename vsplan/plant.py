"""The interface between the closed loop and whatever moves the camera and measures the features.

Two implementations: :class:`vsplan.servo.projection.ProjectionPlant` (free-flying camera, exact
projections + noise, no rendering; used by sweeps and fast tests) and
:class:`vsplan.sim.bullet_plant.BulletPlant` (PyBullet eye-in-hand robot, rendered images, blob detection).
The loop in :mod:`vsplan.servo.loop` only sees this protocol, so both run the same code path. It lives
below both the simulator and the loop (docs/DESIGN.md, "Layers"); this module imports neither PyBullet
nor MCAP.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from vsplan._types import Array


@dataclass
class Observation:
    """What the camera measured at one control frame.

    Attributes
    ----------
    features : ndarray, shape (N, 2)
        Pixel coordinates of the N marks, in the target model's order (correspondence already solved).
        Undefined where ``lost`` is set.
    lost : str or None
        ``None`` if every mark was measured; otherwise a short reason, e.g. ``"mark 2 left the image"``,
        ``"marks 0 and 1 merged"``, ``"mark 3 not detected (occluded)"``.
    image : ndarray or None
        The rendered RGB image, shape (H, W, 3), uint8, when the plant renders (for logging).
    frame : int or None
        The control frame at which the features were measured, when the plant stamps its observations (the
        fault injector does: a dropped frame re-delivers an older measurement, a latency delivers one ``L``
        frames old); None: measured at the frame it is delivered. A controller with ``accepts_stamps``
        is given it (:func:`vsplan.servo.loop.run_servo`).
    """

    features: Array
    lost: str | None = None
    image: NDArray[np.uint8] | None = None
    frame: int | None = None


@dataclass
class ActuationResult:
    """What happened when a camera screw was applied for one control period.

    Attributes
    ----------
    joint_positions, joint_velocities : ndarray, shape (n_joints,)
        Robot state after the period (m or rad; m/s or rad/s). Empty for a free-flying camera.
    joint_limit : str or None
        ``None``, or which joint reached its position limit (e.g. ``"joint 'y' at upper limit 0.8 m"``).
    saturated : bool
        Whether the joint velocity limits scaled the command down.
    """

    joint_positions: Array = field(default_factory=lambda: np.zeros(0))
    joint_velocities: Array = field(default_factory=lambda: np.zeros(0))
    joint_limit: str | None = None
    saturated: bool = False


class Plant(Protocol):
    """A camera that can be moved by a velocity screw and that measures N image points."""

    #: True intrinsic matrix of the simulated camera, shape (3, 3) (what the world is; not the estimate).
    K: Array
    #: ``(width, height)`` in pixels.
    image_size: tuple[int, int]
    #: Control period in seconds (default 1/25 s).
    dt: float

    def observe(self) -> Observation:
        """Measure the features at the current pose."""
        ...

    def apply_camera_twist(self, T: Array) -> ActuationResult:
        """Move for one control period ``dt`` at the camera screw ``T = (v, w)`` (m/s, rad/s, camera frame)."""
        ...

    def camera_pose(self) -> Array:
        """Ground-truth pose of the camera optical frame in the world, ``wMc``, shape (4, 4)."""
        ...

    def target_pose(self) -> Array:
        """Ground-truth pose of the target frame in the world, ``wMo``, shape (4, 4)."""
        ...
