"""A chessboard calibration plate in the simulator, and the views of it used by ``vsplan calibrate``.

Board frame (OpenCV's): inner corner ``(i, j)`` at ``(j * square, i * square, 0)``; the board is seen from
its ``z < 0`` side (z points into the board, as for the target, see :mod:`vsplan.sim.target`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vsplan._types import Array
from vsplan.geometry import check_rigid, make_pose, rotvec_to_matrix
from vsplan.sim.pbutil import pose_to_pos_quat
from vsplan.sim.scene import look_at
from vsplan.sim.world import SimWorld


@dataclass
class Chessboard:
    """White plate with ``(cols + 1) x (rows + 1)`` alternating black squares (visual shapes only).

    Parameters
    ----------
    world : SimWorld
    cols, rows : int
        Inner corners along x and y.
    square : float
        Square side (m).
    wMb : array_like, shape (4, 4)
        Board frame in the world.
    """

    world: SimWorld
    cols: int
    rows: int
    square: float
    wMb: Array
    body_ids: list[int] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        self.wMb = check_rigid(self.wMb, "wMb").copy()
        c = self.world.client
        sq = self.square
        # White plate: one square of margin around the pattern, just behind the squares (+z).
        x0, x1 = -2 * sq, (self.cols + 1) * sq
        y0, y1 = -2 * sq, (self.rows + 1) * sq
        plate_vis = c.createVisualShape(
            c.GEOM_BOX,
            halfExtents=[(x1 - x0) / 2, (y1 - y0) / 2, 0.001],
            rgbaColor=[1, 1, 1, 1],
            visualFramePosition=[(x0 + x1) / 2, (y0 + y1) / 2, 0.0015],
        )
        pos, quat = pose_to_pos_quat(self.wMb)
        self.body_ids.append(
            c.createMultiBody(baseMass=0, baseVisualShapeIndex=plate_vis, basePosition=pos, baseOrientation=quat)
        )
        centres = []
        for a in range(self.cols + 1):
            for b in range(self.rows + 1):
                if (a + b) % 2 == 0:
                    centres.append([(a - 0.5) * sq, (b - 0.5) * sq, -0.0002])
        # One body per square: TinyRenderer drops shapes of large visual-shape arrays (measured).
        square_vis = c.createVisualShape(
            c.GEOM_BOX, halfExtents=[sq / 2, sq / 2, 0.0002], rgbaColor=[0.02, 0.02, 0.02, 1]
        )
        for centre in centres:
            M = self.wMb @ make_pose(np.eye(3), centre)
            p, q = pose_to_pos_quat(M)
            self.body_ids.append(
                c.createMultiBody(baseMass=0, baseVisualShapeIndex=square_vis, basePosition=p, baseOrientation=q)
            )

    @property
    def centre_b(self) -> Array:
        """Centre of the inner-corner grid in the board frame (m), shape (3,)."""
        return np.array([(self.cols - 1) * self.square / 2, (self.rows - 1) * self.square / 2, 0.0])

    def remove(self) -> None:
        """Delete the board's bodies from the world."""
        for bid in self.body_ids:
            self.world.client.removeBody(bid)
        self.body_ids.clear()


def calibration_views(
    board: Chessboard,
    n: int,
    rng: np.random.Generator,
    distance: tuple[float, float] = (0.35, 0.55),
    max_tilt_deg: float = 35.0,
    max_roll_deg: float = 40.0,
) -> list[Array]:
    """``n`` camera poses ``wMc`` looking at the board centre from varied directions (seeded).

    The viewing direction is tilted by up to ``max_tilt_deg`` from the board normal and rolled by up to
    ``max_roll_deg`` about the optical axis, so that the views constrain the intrinsics and the rotations
    between views have non-parallel axes (needed by the hand-eye calibration).
    """
    centre = board.wMb[:3, :3] @ board.centre_b + board.wMb[:3, 3]
    normal_out = -board.wMb[:3, 2]  # towards the viewer
    views = []
    for _ in range(n):
        axis = rng.normal(size=3)
        axis -= (axis @ normal_out) * normal_out
        axis /= np.linalg.norm(axis)
        direction = rotvec_to_matrix(axis * np.deg2rad(rng.uniform(5.0, max_tilt_deg))) @ normal_out
        eye = centre + rng.uniform(*distance) * direction
        # image y (down) along the board's y axis: scene.look_at puts image -y along ``up``
        wMc = look_at(eye, centre + rng.normal(scale=0.01, size=3), up=-board.wMb[:3, 1])
        roll = rotvec_to_matrix([0.0, 0.0, np.deg2rad(rng.uniform(-max_roll_deg, max_roll_deg))])
        wMc[:3, :3] = wMc[:3, :3] @ roll
        views.append(wMc)
    return views
