r"""Online replanning around the tracking law: plan again from the current image when the reference fails.

The planned reference (sec. 2-4) is computed once, from the initial image. A disturbance -- the robot pushed,
the target moved -- leaves it stale: the tracking law of Eq. (14)-(16) then pulls the camera back towards a
reference that no longer leads to the goal image. :class:`ReplanningTracker` wraps a
:class:`~vsplan.control.TrajectoryTrackingIBVS` and, when

* the tracking error ``max_j |s_j - s*_j|`` exceeds ``replan_px`` (every mark measured), or
* the reference is infeasible (the tracking law returns no finite twist with every mark measured),

calls the planner on the *current* image with the same desired image, and continues on the new plan from
that frame (its time law starts from rest at the current image, so the tracking error restarts at zero).
Every replan is an event in the controller's ``info["event"]`` (time, frame, cause, new plan's status, length
and duration), collected by :func:`vsplan.servo.loop.run_servo` in ``ServoResult.events``; the time budget
follows the new reference. Planning takes a few ms, so a replan fits in one control period; replans are at
least ``min_interval_s`` apart.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vsplan._types import Array
from vsplan.control.base import controller_twist
from vsplan.control.trajectory_tracking import TrajectoryTrackingIBVS
from vsplan.errors import InvalidInputError
from vsplan.planning.result import PlanResult

#: Smallest time between two replans (s).
MIN_REPLAN_INTERVAL_S = 1.0


class ReplanningTracker:
    """Tracking of a plan, replanned from the current image when it fails (module docstring).

    Parameters
    ----------
    first : TrajectoryTrackingIBVS
        The controller of the initial plan.
    planner : callable
        ``s (N, 2) px -> PlanResult``: a plan from the current image to the desired image.
    build : callable
        ``PlanResult -> TrajectoryTrackingIBVS`` with the same gains and time law.
    replan_px : float
        Tracking error (px) beyond which the plan is redone.
    min_interval_s : float
        Smallest time between two replans (s).
    max_replans : int
        Replans allowed in one run.
    """

    #: Partial occlusion is handled by the tracking law (no replanning while a mark is missing).
    accepts_partial = True

    def __init__(
        self,
        first: TrajectoryTrackingIBVS,
        planner: Callable[[Array], PlanResult],
        build: Callable[[PlanResult], TrajectoryTrackingIBVS],
        replan_px: float,
        min_interval_s: float = MIN_REPLAN_INTERVAL_S,
        max_replans: int = 20,
    ) -> None:
        if not (math.isfinite(replan_px) and replan_px > 0):
            raise InvalidInputError(f"replan_px must be finite and > 0, got {replan_px}")
        self.first = first
        self.planner = planner
        self.build = build
        self.replan_px = float(replan_px)
        self.min_interval_s = float(min_interval_s)
        self.max_replans = int(max_replans)
        self.dt = first.dt
        self.reset()

    def reset(self) -> None:
        """Back to the initial plan."""
        self.ctl = self.first
        self.ctl.reset()
        self.k0 = 0
        self.last = -math.inf
        self.replans = 0

    @property
    def duration_s(self) -> float:
        """When the current reference ends (s from the start of the run)."""
        return self.k0 * self.dt + self.ctl.duration_s

    def reference_ended(self, k: int) -> bool:
        """Whether the current reference has ended at frame ``k``."""
        return self.ctl.reference_ended(k - self.k0)

    def _cause(self, s: Array, T: Array, info: dict[str, Any]) -> str | None:
        if not np.all(np.isfinite(s)):
            return None
        if not np.all(np.isfinite(T)):
            return "infeasible reference: " + str(info.get("lost") or info.get("failure") or "no finite twist")
        ref = info.get("s_star")
        if ref is None:
            return None
        err = float(np.sqrt(((s - ref) ** 2).sum(axis=1).max()))
        if err > self.replan_px:
            return f"tracking error {err:.1f} px > replan_px = {self.replan_px:g} px"
        return None

    #: A time-stamped measurement is passed on to the tracker (relative to the current plan's start).
    accepts_stamps = True

    def twist(self, s: Array, k: int, measured_at: int | None = None) -> tuple[Array, dict[str, Any]]:
        """The current plan's twist at frame ``k``, after replanning if it has failed (module docstring).

        ``measured_at``: the frame ``s`` was measured at (see :func:`vsplan.control.base.controller_twist`);
        the tracking error that triggers a replan is then that of the measurement moved forward to ``k``."""
        m = None if measured_at is None else measured_at - self.k0
        T, info = controller_twist(self.ctl, s, k - self.k0, m)
        cause = self._cause(np.asarray(info.get("s_predicted", s)), np.asarray(T, dtype=float), info)
        if cause is None or (k - self.last) * self.dt < self.min_interval_s - 1e-9 or self.replans >= self.max_replans:
            return T, info
        self.last = k
        self.replans += 1
        c0 = time.perf_counter()
        event: dict[str, Any] = {"t": k * self.dt, "frame": k, "cause": cause}
        try:
            plan = self.planner(np.array(s, dtype=float))
        except (InvalidInputError, ValueError) as exc:
            event.update(plan_status="error", plan_steps=0, message=str(exc))
            return T, {**info, "event": event}
        event.update(plan_status=str(plan.status), plan_steps=int(plan.steps),
                     plan_time_s=time.perf_counter() - c0)  # fmt: skip
        if not plan.converged:
            event["message"] = plan.message
            return T, {**info, "event": event}
        self.ctl = self.build(plan)
        self.ctl.reset()
        self.k0 = k
        event["duration_s"] = self.ctl.duration_s
        T, info = self.ctl.twist(s, 0)
        return T, {**info, "event": event}


__all__ = ["MIN_REPLAN_INTERVAL_S", "ReplanningTracker"]
