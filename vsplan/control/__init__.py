"""Visual-servoing control laws behind one interface, :class:`Controller`.

* :class:`TrajectoryTrackingIBVS` -- the paper's tracking of planned image trajectories (sec. 4, Eq. 14-16);
  on a plan made with ``repulsion=False`` it is the "planned method without repulsion".
* :class:`ClassicalIBVS` -- ``L-hat`` at the desired features, the current features or their mean.
* :class:`PBVS` -- pose from PnP, camera origin on a straight line (Chaumette & Hutchinson 2006).
* :class:`Servo25D` -- 2 1/2 D visual servoing (Malis, Chaumette & Boudet 1999).

This package imports neither PyBullet nor MCAP.
"""

from vsplan.control.base import Controller, pinv_full_rank
from vsplan.control.ibvs import ClassicalIBVS, InteractionModel
from vsplan.control.pbvs import PBVS
from vsplan.control.servo25d import Servo25D, interaction_matrix_25d
from vsplan.control.trajectory_tracking import TrajectoryTrackingIBVS

__all__ = [
    "PBVS",
    "ClassicalIBVS",
    "Controller",
    "InteractionModel",
    "Servo25D",
    "TrajectoryTrackingIBVS",
    "interaction_matrix_25d",
    "pinv_full_rank",
]
