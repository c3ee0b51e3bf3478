"""The closed loop's common frames compiled: a noise-free projection plant driven by the tracking law.

:func:`compiled_frames` says whether a run of :func:`vsplan.servo.loop.run_servo` qualifies (a
:class:`~vsplan.servo.projection.ProjectionPlant` without noise or position limits, a
:class:`~vsplan.control.trajectory_tracking.TrajectoryTrackingIBVS` whose unstamped frames are compiled, no
``on_frame``, no images kept, noise-free convergence rule; also a :class:`~vsplan.control.plane_normal.PlaneNormalCheck`
once it has decided); :meth:`CompiledFrames.run` then runs frames in one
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

from vsplan.control.plane_normal import PlaneNormalCheck
from vsplan.control.trajectory_tracking import TrajectoryTrackingIBVS
from vsplan.servo.projection import ProjectionPlant


class _Block:
    """Frames ``k0 .. k1 - 1`` run compiled: their record columns, in the order of the loop's rows."""

    def __init__(self, run: CompiledFrames, k0: int, k1: int, s_ref: Any, k_end: int, k_off: int) -> None:
        self.run, self.k0, self.k1 = run, k0, k1
        self.s_ref, self.k_end, self.k_off = s_ref, k_end, k_off  # the law's reference (the law of these frames)

    def columns(self) -> list[Any]:
        """One piece per record key (``vsplan.servo.loop._RECORD_KEYS``' order): the frames' values stacked as the
        loop stacks its rows (lists for the record-only keys; ``math.dist`` for the translation error and the
        distance, as the loop computes them)."""
        r, k0, k1 = self.run, self.k0, self.k1
        n = k1 - k0
        ks = np.arange(k0, k1)
        t = r.M[k0:k1, :3, 3].tolist()
        none = [None] * n
        s_star = self.s_ref[np.minimum(ks - self.k_off, self.k_end)]
        return [ks * r.dt, ks, r.S[k0:k1].copy(), s_star, r.E[k0:k1].copy(), [math.nan] * n, r.T[k0:k1].copy(),
                np.empty((n, 0)), np.empty((n, 0)), r.M[k0:k1].copy(), np.array([math.dist(ti, r.tg) for ti in t]),
                none, none, np.array([math.dist(ti, r.to) for ti in t]), np.zeros(n, dtype=bool),
                np.zeros(n, dtype=bool), np.ones((n, len(r.all_marks)), dtype=bool)]  # fmt: skip


def _current_law(controller: Any) -> tuple[TrajectoryTrackingIBVS, int] | None:
    """The tracking law that computes the controller's next frames and the loop's frame of its frame 0: the
    controller itself, or a plane-normal check's current plan once its question is decided (it then passes every
    frame on unchanged); None otherwise."""
    if "twist" in vars(controller):  # the instance's own twist (a recording wrapper): it must see every frame
        return None
    if type(controller) is TrajectoryTrackingIBVS:
        return controller, 0
    if type(controller) is PlaneNormalCheck and controller.decision is not None:
        inner = controller.ctl
        if type(inner) is TrajectoryTrackingIBVS and "twist" not in vars(inner):
            return inner, int(controller.k0)
    return None


class CompiledFrames:
    """The buffers and constants of the compiled frames of one run (:func:`compiled_frames` builds it).

    Parameters
    ----------
    loop : vsplan.servo.loop._ServoLoop
        The run's state (its goal, tolerances, timeout frame, rows).
    """

    def __init__(self, loop: Any) -> None:
        self.controller, self.plant = loop.controller, loop.plant
        self._allocate(loop.k_timeout + 1, loop.n)
        self.dt, self.tg, self.to, self.all_marks = loop.dt, loop.tg, loop.to, loop.all_marks
        from vsplan.servo._kernels import tracking_frames  # numba (as the plant's kernels)

        self._frames = tracking_frames

    def _allocate(self, frames: int, n: int) -> None:
        """Record buffers for frames ``0 .. frames - 1`` (the run ends at its timeout frame at the latest), the
        frames already recorded kept."""
        old = getattr(self, "S", None)
        S, M, T = np.empty((frames, n, 2)), np.empty((frames, 4, 4)), np.empty((frames, 6))
        E, O = np.empty(frames), np.empty((frames, 18 + 2 * n))
        if old is not None:
            f = old.shape[0]
            S[:f], M[:f], T[:f], E[:f], O[:f] = self.S, self.M, self.T, self.E, self.O
        self.S, self.M, self.T, self.E, self.O = S, M, T, E, O

    def run(self, loop: Any) -> None:
        """Run the frames from ``loop.k`` compiled and append them to the loop's record; ``loop.k`` becomes the
        first frame not run (the loop runs it). Nothing where the controller's next frames are not compiled."""
        current = _current_law(self.controller)
        law = None if current is None else current[0].compiled_frames(current[1])
        if law is None:
            return
        ctl = current[0]  # type: ignore[index]
        if loop.k_timeout + 1 > self.S.shape[0]:  # a new reference (a replan) moved the timeout: larger buffers
            self._allocate(loop.k_timeout + 1, loop.n)
        st = loop.settings
        lc = np.array([st.tol_px, loop.max_err, st.max_distance_m, float(loop.k_timeout), *loop.to])
        wP, wMc, pc = self.plant.compiled_inputs()
        xi, final, x_prev, T_prev, have = ctl.compiled_state()
        fin = np.array([final])
        k0 = loop.k
        t0 = time.perf_counter()
        k1 = self._frames(k0, self.S.shape[0], wP, wMc, pc, lc, loop.goal_c, law.packed, law.carry, law.cst, law.cc,
                          law.mode, xi, fin, law.w_k, law.L_k, law.P_obs, x_prev, T_prev, have, self.S, self.M,
                          self.T, self.E, self.O)  # fmt: skip
        elapsed = time.perf_counter() - t0
        if k1 == k0:
            return
        ctl.set_compiled_state(xi, bool(fin[0]), x_prev, T_prev, have)
        if ctl is not self.controller:
            self.controller._x_prev = None  # the plane-normal check's own, as each frame it passes on leaves it
        k_off = current[1]  # type: ignore[index]
        loop.rows.append(_Block(self, k0, k1, ctl.s_ref, ctl.K_end, k_off))
        loop.infos.extend([ctl.compiled_info(k - k_off, self.O[k]) for k in range(k0, k1)])
        loop.ctime.extend([elapsed / (k1 - k0)] * (k1 - k0))
        loop.iterations += k1 - k0
        if loop.n_joints is None:
            loop.n_joints = 0
        loop.occluded = 0
        loop.k = k1


def compiled_frames(loop: Any) -> CompiledFrames | None:
    """The compiled frames of the run ``loop`` (a ``vsplan.servo.loop._ServoLoop`` before its first frame), or None
    where the run does not qualify (module docstring)."""
    if type(loop.plant) is not ProjectionPlant or type(loop.controller) not in (TrajectoryTrackingIBVS,
                                                                                PlaneNormalCheck):  # fmt: skip
        return None
    if loop.stream or loop.images is not None or loop.moving or loop.noisy:
        return None
    if loop.plant.compiled_inputs() is None:
        return None
    return CompiledFrames(loop)


def block_columns(block: Any) -> list[Any] | None:
    """The record columns of a row of the loop that is a compiled block, else None."""
    return block.columns() if type(block) is _Block else None
