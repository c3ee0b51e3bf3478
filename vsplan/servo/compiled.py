"""The closed loop's common frames compiled: a noise-free projection plant driven by the tracking law.

:func:`compiled_frames` says whether a run of :func:`vsplan.servo.loop.run_servo` qualifies (a
:class:`~vsplan.servo.projection.ProjectionPlant` without noise or position limits, a
:class:`~vsplan.control.trajectory_tracking.TrajectoryTrackingIBVS` whose unstamped frames are compiled, no
``on_frame``, no images kept, noise-free convergence rule); :meth:`CompiledFrames.run` then runs frames in one
call of :func:`vsplan.servo._kernels.tracking_frames` (plant, feature error, law, integration, record) until a
frame that may end the run or leaves the common case, which the loop's own :meth:`_ServoLoop.frame` then runs:
every decision and message stays the loop's. The records are the loop's bit for bit
(``tests/test_servo_compiled.py``); ``compute_time_s`` of a compiled frame is its share of the compiled call,
plant included (the plant's part is a few hundred nanoseconds and cannot be timed apart inside the call).

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from vsplan.control.trajectory_tracking import CompiledLaw, TrajectoryTrackingIBVS
from vsplan.servo.projection import ProjectionPlant


class _Block:
    """Frames ``k0 .. k1 - 1`` run compiled: their record columns, in the order of the loop's rows."""

    def __init__(self, run: CompiledFrames, k0: int, k1: int) -> None:
        self.run, self.k0, self.k1 = run, k0, k1

    def columns(self) -> list[Any]:
        """One piece per record key (``vsplan.servo.loop._RECORD_KEYS``' order): the frames' values stacked as the
        loop stacks its rows (lists for the record-only keys; ``math.dist`` for the translation error and the
        distance, as the loop computes them)."""
        r, k0, k1 = self.run, self.k0, self.k1
        n = k1 - k0
        ks = np.arange(k0, k1)
        t = r.M[k0:k1, :3, 3].tolist()
        none = [None] * n
        return [ks * r.dt, ks, r.S[k0:k1], r.s_ref[np.minimum(ks, r.k_end)], r.E[k0:k1], [math.nan] * n,
                r.T[k0:k1], np.empty((n, 0)), np.empty((n, 0)), r.M[k0:k1], np.array([math.dist(ti, r.tg) for ti in t]),
                none, none, np.array([math.dist(ti, r.to) for ti in t]), np.zeros(n, dtype=bool),
                np.zeros(n, dtype=bool), np.ones((n, len(r.all_marks)), dtype=bool)]  # fmt: skip


class CompiledFrames:
    """The buffers and constants of the compiled frames of one run (:func:`compiled_frames` builds it).

    Parameters
    ----------
    loop : vsplan.servo.loop._ServoLoop
        The run's state (its goal, tolerances, timeout frame, rows).
    law : CompiledLaw
        The tracking law's arrays.
    """

    def __init__(self, loop: Any, law: CompiledLaw) -> None:
        self.law, self.controller, self.plant = law, loop.controller, loop.plant
        st = loop.settings
        F = loop.k_timeout + 1  # the run ends at the timeout frame at the latest (the law has no events)
        n = loop.n
        self.S, self.M, self.T = np.empty((F, n, 2)), np.empty((F, 4, 4)), np.empty((F, 6))
        self.E, self.O = np.empty(F), np.empty((F, law.out_len))
        self.lc = np.array([st.tol_px, loop.max_err, st.max_distance_m, float(loop.k_timeout), *loop.to])
        self.dt, self.tg, self.to, self.all_marks = loop.dt, loop.tg, loop.to, loop.all_marks
        self.k_end = self.controller.K_end
        self.s_ref = self.controller.s_ref
        from vsplan.servo._kernels import tracking_frames  # numba (as the plant's kernels)

        self._frames = tracking_frames

    def run(self, loop: Any) -> None:
        """Run the frames from ``loop.k`` compiled and append them to the loop's record; ``loop.k`` becomes the
        first frame not run (the loop runs it)."""
        law, ctl = self.law, self.controller
        wP, wMc, pc = self.plant.compiled_inputs()
        xi, final = ctl.compiled_state()
        fin = np.array([final])
        k0 = loop.k
        t0 = time.perf_counter()
        k1 = self._frames(k0, self.S.shape[0], wP, wMc, pc, self.lc, loop.goal_c, law.packed, law.carry,
                          law.cst, law.cc, law.mode, xi, fin, law.w_k, law.L_k, self.S, self.M, self.T, self.E,
                          self.O)  # fmt: skip
        elapsed = time.perf_counter() - t0
        if k1 == k0:
            return
        ctl.set_compiled_state(xi, bool(fin[0]))
        loop.rows.append(_Block(self, k0, k1))
        loop.infos.extend([ctl.compiled_info(k, self.O[k]) for k in range(k0, k1)])
        loop.ctime.extend([elapsed / (k1 - k0)] * (k1 - k0))
        loop.iterations += k1 - k0
        if loop.n_joints is None:
            loop.n_joints = 0
        loop.occluded = 0
        loop.k = k1


def compiled_frames(loop: Any) -> CompiledFrames | None:
    """The compiled frames of the run ``loop`` (a ``vsplan.servo.loop._ServoLoop`` before its first frame), or None
    where the run does not qualify (module docstring)."""
    if type(loop.plant) is not ProjectionPlant or type(loop.controller) is not TrajectoryTrackingIBVS:
        return None
    if loop.stream or loop.images is not None or loop.moving or loop.noisy:
        return None
    if loop.plant.compiled_inputs() is None:
        return None
    law = loop.controller.compiled_frames()
    if law is None:
        return None
    return CompiledFrames(loop, law)


def block_columns(block: Any) -> list[Any] | None:
    """The record columns of a row of the loop that is a compiled block, else None."""
    return block.columns() if type(block) is _Block else None
