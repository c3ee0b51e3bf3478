"""Image-space path planning (Mezouar & Chaumette 2000, sec. 2 and 3).

Entry points: :func:`plan_known_target` (sec. 2) and :func:`plan_planar_target` (sec. 3). Both return a
:class:`PlanResult`. ``implementation="fast"`` (default) runs the path generator (Eq. 1) in a compiled
kernel (:mod:`vsplan.planning.fast`, numba imported on first use); ``implementation="reference"`` runs the
readable :func:`vsplan.planning.core.generate_path`; both give the same path. This package imports neither
PyBullet nor MCAP.
"""

from vsplan.planning.core import PlannerOptions
from vsplan.planning.known import plan_known_target
from vsplan.planning.planar import plan_planar_target
from vsplan.planning.result import FAILURE_CLASSES, PlanResult, PlanStatus, failure_class

__all__ = [
    "FAILURE_CLASSES",
    "PlanResult",
    "PlanStatus",
    "PlannerOptions",
    "failure_class",
    "plan_known_target",
    "plan_planar_target",
]
