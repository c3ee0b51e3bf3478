"""Fault injection between the camera and the controller: :class:`FaultyPlant` wraps any :class:`Plant`.

The faults (all off by default; the pipeline takes them from the config's ``[faults]`` section, see
:class:`vsplan.config.FaultsConfig`) act on what the controller is given, frame by frame. The camera,
the detector and the tracker of the wrapped plant still process every frame; only the delivery of the
measurement to the control law is affected (as on a lossy or slow link between a vision PC and a robot
controller). The motion and the ground-truth pose are never affected, so the loop's convergence rule,
which checks the *true* camera pose as well as the delivered features, cannot report ``converged`` for
a camera that is not at the goal.

* **Dropped frames** (``drop_fraction = p``): at every frame ``k >= 1``, with probability ``p``, the
  frame's measurement is not delivered and :meth:`FaultyPlant.observe` returns the previously delivered
  observation again (same features, same ``lost``, same image, same time stamp): the controller is given
  stale features for one more period, stamped with the frame they were measured at
  (:attr:`vsplan.plant.Observation.frame`). One uniform number is drawn from ``rng`` per frame (frame 0 included, where
  nothing can be dropped), so the drop pattern depends only on the seed and the frame index.
* **Latency** (``latency_frames = L``): the observation delivered at frame ``k`` is the one measured at
  frame ``k - L`` (at frames ``k < L``: the one measured at frame 0), stamped with that frame. The twist
  computed from it is applied at once, i.e. the controller acts on an image ``L`` periods old.
* **Occlusion** (``occlude_marks = (j, ...)``, ``occlude_start_frame = k0``, ``occlude_frames = K``): the
  marks are hidden during frames ``k0 .. k0 + K - 1``. With an :class:`Occluder` (the PyBullet one,
  :class:`vsplan.sim.target.MarkOccluder`, puts a dark disk over the mark in the rendered scene) the
  occlusion is physical: the detector does not see the mark and the tracker reports it missing. Without
  one, the mark's feature is blanked (NaN) in the observation and ``lost`` says so. Either way the
  observation's ``lost`` reason is suffixed with the injected occlusion, so the run's outcome names it.
  The loop (:func:`vsplan.servo.loop.run_servo`) servos on the marks still measured while they suffice
  (``ServoSettings.max_occlusion_s``, ``min_marks``); the tracker predicts the hidden ones and re-acquires
  them (:class:`vsplan.vision.mark_tracking.MarkTracker`).
* **Push** (``push_start_s``, ``push_duration_s``, ``push_twist``): during that window the camera screw
  ``push_twist`` (m/s, rad/s, camera frame) is added to the commanded one: a disturbance of the motion
  (the robot is shoved), not of the measurement.
* **Target move** (``target_move_s``, ``target_move``, ``target_move_duration_s``): from ``target_move_s``
  the target moves by ``oMo' = target_move`` (4x4, in the target's own frame) at a constant screw over
  ``target_move_duration_s`` (a plate slid, not teleported: the tracker follows it) through the ``mover``
  callback (the PyBullet plate, :meth:`vsplan.sim.target.PlanarTarget.set_pose`, or
  :meth:`vsplan.servo.projection.ProjectionPlant.move_target`). The goal pose moves with it.

Every delivered observation carries the frame it was measured at (``Observation.frame``): the tracking law
moves a stale or late measurement forward by the motion its model predicts for the twists applied since
(:meth:`vsplan.control.trajectory_tracking.TrajectoryTrackingIBVS.twist`); the regulators ignore the stamp.

Order within a frame: target move and occlusion (before measuring) -> measure -> latency -> drop; the push is
added when the frame's twist is applied. Pixel noise is the
wrapped plant's own (``NoiseSettings.feature_std_px`` of :class:`~vsplan.sim.bullet_plant.BulletPlant`).

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from vsplan.config import FaultsConfig
from vsplan.errors import InvalidInputError
from vsplan.plant import ActuationResult, Array, Observation, Plant

#: The faults' defaults (all off): :class:`vsplan.config.FaultsConfig`'s.
_DEFAULTS = FaultsConfig()


class Occluder(Protocol):
    """Something that can physically hide a mark of the target from the camera."""

    def occlude(self, mark: int) -> None:
        """Hide mark ``mark`` (model order) from the next rendered frame on."""
        ...

    def reveal(self, mark: int) -> None:
        """Show mark ``mark`` again."""
        ...


@dataclass(frozen=True)
class FaultSettings:
    """What :class:`FaultyPlant` injects (every fault off by default).

    Attributes
    ----------
    drop_fraction : float
        Probability, in ``[0, 1)``, that a frame's measurement is not delivered (the previous one is).
    latency_frames : int
        Delay (frames, >= 0) of every delivered measurement.
    occlude_mark : int or sequence of int
        Mark(s) hidden by the occlusion fault (model order), ``-1`` (or empty) for none.
    occlude_start_frame : int
        First occluded frame.
    occlude_frames : int
        Number of occluded frames (0: no occlusion).
    push_start_s : float or None
        Start of the push (s of simulated time); None: no push.
    push_duration_s : float
        Its duration (s).
    push_twist : tuple of 6 float
        Camera screw added during the push (m/s, rad/s, camera frame).
    target_move_s : float or None
        When the target moves (s); None: never.
    target_move : array_like, shape (4, 4) or None
        ``oMo'``: the move in the target's frame (rigid).
    target_move_duration_s : float
        Over how long the move is made (s).
    """

    drop_fraction: float = _DEFAULTS.drop_fraction
    latency_frames: int = _DEFAULTS.latency_frames
    occlude_mark: int | tuple[int, ...] = _DEFAULTS.occlude_mark  # type: ignore[assignment]
    occlude_start_frame: int = _DEFAULTS.occlude_start_frame
    occlude_frames: int = _DEFAULTS.occlude_frames
    push_start_s: float | None = _DEFAULTS.push_time_s
    push_duration_s: float = _DEFAULTS.push_duration_s
    push_twist: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    target_move_s: float | None = _DEFAULTS.target_move_time_s
    target_move: Any = None
    target_move_duration_s: float = _DEFAULTS.target_move_duration_s

    @classmethod
    def from_config(cls, faults: FaultsConfig) -> FaultSettings:
        """The faults of a ``[faults]`` section (its pixel noise is the plant's, not here; deg -> rad, mm -> m)."""
        from vsplan.geometry import pose_from_thetau

        v, w = faults.push_twist[:3], faults.push_twist[3:]
        move = pose_from_thetau(np.asarray(faults.target_move_t_mm) / 1000.0, np.radians(faults.target_move_rotvec_deg))
        marks = faults.occlude_mark if isinstance(faults.occlude_mark, int) else tuple(faults.occlude_mark)
        return cls(
            drop_fraction=faults.drop_fraction, latency_frames=faults.latency_frames, occlude_mark=marks,
            occlude_start_frame=faults.occlude_start_frame, occlude_frames=faults.occlude_frames,
            push_start_s=faults.push_time_s, push_duration_s=faults.push_duration_s,
            push_twist=(*map(float, v), *map(math.radians, w)),  # type: ignore[arg-type]
            target_move_s=faults.target_move_time_s, target_move=move,
            target_move_duration_s=faults.target_move_duration_s,
        )  # fmt: skip

    def __post_init__(self) -> None:
        p = float(self.drop_fraction)
        if not (math.isfinite(p) and 0.0 <= p < 1.0):
            raise InvalidInputError(f"faults.drop_fraction must be in [0, 1), got {self.drop_fraction}")
        for name in ("latency_frames", "occlude_start_frame", "occlude_frames"):
            if int(getattr(self, name)) < 0:
                raise InvalidInputError(f"faults.{name} must be >= 0, got {getattr(self, name)}")
        marks = (self.occlude_mark,) if isinstance(self.occlude_mark, int) else tuple(self.occlude_mark)
        if any(int(j) < -1 for j in marks):
            raise InvalidInputError(f"faults.occlude_mark must be a mark index or -1, got {self.occlude_mark}")
        object.__setattr__(self, "_marks", tuple(sorted({int(j) for j in marks if int(j) >= 0})))
        if self.push_start_s is not None:
            tw = np.asarray(self.push_twist, dtype=float)
            if not (
                math.isfinite(self.push_start_s)
                and self.push_start_s >= 0
                and tw.shape == (6,)
                and np.all(np.isfinite(tw))
                and math.isfinite(self.push_duration_s)
                and self.push_duration_s > 0
            ):
                raise InvalidInputError("faults.push: start >= 0 s, duration > 0 s and a finite 6-vector twist needed")
        if self.target_move_s is not None:
            from vsplan.geometry import check_rigid

            if not (math.isfinite(self.target_move_s) and self.target_move_s >= 0):
                raise InvalidInputError(f"faults.target_move_s must be >= 0, got {self.target_move_s}")
            object.__setattr__(self, "target_move", check_rigid(self.target_move, "faults.target_move").copy())

    @property
    def occluded_marks(self) -> tuple[int, ...]:
        """The marks the occlusion hides (model order)."""
        return self._marks  # type: ignore[attr-defined, no-any-return]

    @property
    def occludes(self) -> bool:
        """Whether an occlusion is configured."""
        return bool(self.occluded_marks) and self.occlude_frames > 0

    @property
    def pushes(self) -> bool:
        """Whether a push is configured."""
        return self.push_start_s is not None

    @property
    def moves_target(self) -> bool:
        """Whether a target move is configured."""
        return self.target_move_s is not None

    @property
    def enabled(self) -> bool:
        """Whether any fault is injected."""
        return (self.drop_fraction > 0 or self.latency_frames > 0 or self.occludes or self.pushes
                or self.moves_target)  # fmt: skip

    def occluded_at(self, k: int) -> bool:
        """Whether frame ``k`` is inside the occlusion window."""
        return self.occludes and self.occlude_start_frame <= k < self.occlude_start_frame + self.occlude_frames

    def describe_occlusion(self) -> str:
        """``"mark j occluded at frames k0..k1 (fault injection)"`` (``"marks i, j ..."`` for several)."""
        k0 = self.occlude_start_frame
        m = self.occluded_marks
        which = f"mark {m[0]}" if len(m) == 1 else "marks " + ", ".join(str(j) for j in m)
        return f"{which} occluded at frames {k0}..{k0 + self.occlude_frames - 1} (fault injection)"


@dataclass
class FaultLog:
    """What :class:`FaultyPlant` did, frame by frame (for the log's metadata).

    Attributes
    ----------
    dropped : list of int
        Frames whose measurement was not delivered (the previous one was).
    occluded : list of int
        Frames measured with the mark hidden.
    pushed : list of int
        Frames whose twist had the push added.
    target_moved : int or None
        Frame at which the target was moved.
    frames : int
        Frames observed so far.
    """

    dropped: list[int] = field(default_factory=list)
    occluded: list[int] = field(default_factory=list)
    pushed: list[int] = field(default_factory=list)
    target_moved: int | None = None
    frames: int = 0


def _screw_fraction(M: Array, f: float) -> Array:
    """``exp(f log M)`` for a rigid ``M``: the fraction ``f`` of the constant-screw motion (rotation vector and
    translation scaled together; exact at ``f = 0`` and ``f = 1``)."""
    from vsplan.geometry import make_pose, matrix_to_rotvec, rotvec_to_matrix

    M = np.asarray(M, dtype=float)
    return make_pose(rotvec_to_matrix(f * matrix_to_rotvec(M[:3, :3])), f * M[:3, 3])


def _default_mover(plant: Any) -> Callable[[Array], None] | None:
    """How to move the target of ``plant``: its ``move_target`` (projection plant), or its PyBullet target's
    ``set_pose`` (``wMo <- wMo oMo'``); None if it has neither."""
    move = getattr(plant, "move_target", None)
    if callable(move):
        return move  # type: ignore[no-any-return]
    target = getattr(plant, "target", None)
    if target is not None and callable(getattr(target, "set_pose", None)):
        return lambda M: target.set_pose(np.asarray(target.wMo, dtype=float) @ M)
    return None


class FaultyPlant:
    """A :class:`~vsplan.plant.Plant` that injects the faults of :class:`FaultSettings` into another.

    Parameters
    ----------
    plant : Plant
        The wrapped plant (moves the camera, measures the features).
    settings : FaultSettings
    rng : numpy.random.Generator, optional
        Required when ``settings.drop_fraction > 0`` (pass the stage's seeded generator).
    occluder : Occluder, optional
        Physical occlusion (e.g. :class:`vsplan.sim.target.MarkOccluder`); without one the occluded mark
        is blanked in the observation.
    mover : callable, optional
        ``mover(oMo')`` moves the target by ``oMo'`` (4, 4); required with ``settings.target_move_s``.

    Raises
    ------
    InvalidInputError
        ``drop_fraction > 0`` without ``rng``.
    """

    def __init__(
        self,
        plant: Plant,
        settings: FaultSettings,
        rng: np.random.Generator | None = None,
        occluder: Occluder | None = None,
        mover: Callable[[Array], None] | None = None,
    ) -> None:
        if settings.drop_fraction > 0 and rng is None:
            raise InvalidInputError("faults.drop_fraction > 0: pass a numpy.random.Generator as rng")
        if settings.moves_target and mover is None:
            mover = _default_mover(plant)
            if mover is None:
                raise InvalidInputError("faults.target_move_s is set: pass a mover (a callable moving the target)")
        self.mover = mover
        self._moved_fraction = 0.0
        self.plant = plant
        self.settings = settings
        self.rng = rng
        self.occluder = occluder
        self.log = FaultLog()
        self._history: deque[Observation] = deque(maxlen=int(settings.latency_frames) + 1)
        self._delivered: Observation | None = None
        self._hidden = False

    @property
    def moves_target(self) -> bool:
        """Whether the target may move during the run (the loop then follows the goal pose)."""
        return self.settings.moves_target

    # ------------------------------------------------------------------ the Plant protocol, delegated
    @property
    def K(self) -> Array:
        """True intrinsics of the wrapped plant."""
        return self.plant.K

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` of the wrapped plant."""
        return self.plant.image_size

    @property
    def dt(self) -> float:
        """Control period of the wrapped plant (s)."""
        return self.plant.dt

    def apply_camera_twist(self, T: Array) -> ActuationResult:
        """Forwarded, with the push added during its window (the frame is the one last observed)."""
        st = self.settings
        k = self.log.frames - 1
        if st.pushes and st.push_start_s is not None:
            t = k * self.plant.dt
            if st.push_start_s - 1e-9 <= t < st.push_start_s + st.push_duration_s - 1e-9:
                self.log.pushed.append(k)
                T = np.asarray(T, dtype=float) + np.asarray(st.push_twist, dtype=float)
        return self.plant.apply_camera_twist(T)

    def camera_pose(self) -> Array:
        """Ground truth of the wrapped plant (never faulty)."""
        return self.plant.camera_pose()

    def target_pose(self) -> Array:
        """Ground truth of the wrapped plant (never faulty)."""
        return self.plant.target_pose()

    def __getattr__(self, name: str) -> Any:
        # anything else (projected_marks, reset_tracking, ...) is the wrapped plant's
        if name == "plant":
            raise AttributeError(name)
        return getattr(self.plant, name)

    # ------------------------------------------------------------------------------------ measuring
    def _set_occlusion(self, k: int) -> bool:
        st = self.settings
        hide = st.occluded_at(k)
        if self.occluder is not None and hide != self._hidden:
            for j in st.occluded_marks:
                if hide:
                    self.occluder.occlude(j)
                else:
                    self.occluder.reveal(j)
        self._hidden = hide
        return hide

    def _move_target(self, k: int) -> None:
        st = self.settings
        if not st.moves_target or st.target_move_s is None:
            return
        f = min(1.0, max(0.0, (k * self.plant.dt - st.target_move_s) / st.target_move_duration_s + 1e-12))
        if f <= self._moved_fraction or (f <= 0.0 and k * self.plant.dt < st.target_move_s - 1e-9):
            return
        assert self.mover is not None
        if self.log.target_moved is None:
            self.log.target_moved = k
        step = np.linalg.inv(_screw_fraction(st.target_move, self._moved_fraction)) @ _screw_fraction(st.target_move, f)
        self.mover(step)
        self._moved_fraction = f

    def _measure(self, k: int) -> Observation:
        self._move_target(k)
        hidden = self._set_occlusion(k)
        obs = self.plant.observe()
        if not hidden:
            return replace(obs, frame=k)
        self.log.occluded.append(k)
        st = self.settings
        feats = np.array(obs.features, dtype=float, copy=True)
        lost = obs.lost
        if self.occluder is None:
            for j in st.occluded_marks:
                if 0 <= j < feats.shape[0]:
                    feats[j] = np.nan
                    blank = f"mark {j} not measured"
                    lost = blank if lost is None else f"{lost}; {blank}"
        if lost is not None:
            lost = f"{lost} ({st.describe_occlusion()})"
        return Observation(features=feats, lost=lost, image=obs.image, frame=k)

    def observe(self) -> Observation:
        """The observation delivered to the controller this frame (see the module docstring)."""
        k = self.log.frames
        self.log.frames += 1
        self._history.append(self._measure(k))
        obs = self._history[0]  # measured max(0, k - L) frames ago
        if self.rng is not None and self.settings.drop_fraction > 0:
            u = float(self.rng.random())
            if self._delivered is not None and u < self.settings.drop_fraction:
                self.log.dropped.append(k)
                obs = self._delivered
        self._delivered = obs
        return obs

    def release(self) -> None:
        """Remove any occluder still in place."""
        if self.occluder is not None and self._hidden:
            for j in self.settings.occluded_marks:
                self.occluder.reveal(j)
        self._hidden = False


__all__ = ["FaultLog", "FaultSettings", "FaultyPlant", "Occluder"]
