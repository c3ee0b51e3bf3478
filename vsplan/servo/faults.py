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
  observation again (same features, same ``lost``, same image): the controller reuses stale features
  for one more period. One uniform number is drawn from ``rng`` per frame (frame 0 included, where
  nothing can be dropped), so the drop pattern depends only on the seed and the frame index.
* **Latency** (``latency_frames = L``): the observation delivered at frame ``k`` is the one measured at
  frame ``k - L`` (at frames ``k < L``: the one measured at frame 0). The twist computed from it is
  applied at once, i.e. the controller acts on an image ``L`` periods old.
* **Occlusion** (``occlude_mark = j``, ``occlude_start_frame = k0``, ``occlude_frames = K``): mark ``j``
  is hidden during frames ``k0 .. k0 + K - 1``. With an :class:`Occluder` (the PyBullet one,
  :class:`vsplan.sim.target.MarkOccluder`, puts a dark disk over the mark in the rendered scene) the
  occlusion is physical: the detector does not see the mark and the tracker reports it missing. Without
  one, the mark's feature is blanked (NaN) in the observation and ``lost`` says so. Either way the
  observation's ``lost`` reason is suffixed with the injected occlusion, so the run's outcome names it.
  vsplan has **no re-acquisition**: the loop (:func:`vsplan.servo.loop.run_servo`) ends with
  ``feature_lost`` at the first delivered frame with a missing mark.

Order within a frame: occlusion (before measuring) -> measure -> latency -> drop. Pixel noise is the
wrapped plant's own (``NoiseSettings.feature_std_px`` of :class:`~vsplan.sim.plant.BulletPlant`).

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from vsplan.camera import InvalidInputError
from vsplan.config import FaultsConfig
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
    occlude_mark : int
        Mark hidden by the occlusion fault (model order), ``-1`` for none.
    occlude_start_frame : int
        First occluded frame.
    occlude_frames : int
        Number of occluded frames (0: no occlusion).
    """

    drop_fraction: float = _DEFAULTS.drop_fraction
    latency_frames: int = _DEFAULTS.latency_frames
    occlude_mark: int = _DEFAULTS.occlude_mark
    occlude_start_frame: int = _DEFAULTS.occlude_start_frame
    occlude_frames: int = _DEFAULTS.occlude_frames

    @classmethod
    def from_config(cls, faults: FaultsConfig) -> FaultSettings:
        """The faults of a ``[faults]`` section (its pixel noise is the plant's, not here)."""
        return cls(
            drop_fraction=faults.drop_fraction, latency_frames=faults.latency_frames, occlude_mark=faults.occlude_mark,
            occlude_start_frame=faults.occlude_start_frame, occlude_frames=faults.occlude_frames,
        )  # fmt: skip

    def __post_init__(self) -> None:
        p = float(self.drop_fraction)
        if not (math.isfinite(p) and 0.0 <= p < 1.0):
            raise InvalidInputError(f"faults.drop_fraction must be in [0, 1), got {self.drop_fraction}")
        for name in ("latency_frames", "occlude_start_frame", "occlude_frames"):
            if int(getattr(self, name)) < 0:
                raise InvalidInputError(f"faults.{name} must be >= 0, got {getattr(self, name)}")
        if int(self.occlude_mark) < -1:
            raise InvalidInputError(f"faults.occlude_mark must be a mark index or -1, got {self.occlude_mark}")

    @property
    def occludes(self) -> bool:
        """Whether an occlusion is configured."""
        return self.occlude_mark >= 0 and self.occlude_frames > 0

    @property
    def enabled(self) -> bool:
        """Whether any fault is injected."""
        return self.drop_fraction > 0 or self.latency_frames > 0 or self.occludes

    def occluded_at(self, k: int) -> bool:
        """Whether frame ``k`` is inside the occlusion window."""
        return self.occludes and self.occlude_start_frame <= k < self.occlude_start_frame + self.occlude_frames

    def describe_occlusion(self) -> str:
        """``"mark j occluded at frames k0..k1 (fault injection)"``."""
        k0 = self.occlude_start_frame
        return f"mark {self.occlude_mark} occluded at frames {k0}..{k0 + self.occlude_frames - 1} (fault injection)"


@dataclass
class FaultLog:
    """What :class:`FaultyPlant` did, frame by frame (for the log's metadata).

    Attributes
    ----------
    dropped : list of int
        Frames whose measurement was not delivered (the previous one was).
    occluded : list of int
        Frames measured with the mark hidden.
    frames : int
        Frames observed so far.
    """

    dropped: list[int] = field(default_factory=list)
    occluded: list[int] = field(default_factory=list)
    frames: int = 0


class FaultyPlant:
    """A :class:`~vsplan.servo.plant.Plant` that injects the faults of :class:`FaultSettings` into another.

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
    ) -> None:
        if settings.drop_fraction > 0 and rng is None:
            raise InvalidInputError("faults.drop_fraction > 0: pass a numpy.random.Generator as rng")
        self.plant = plant
        self.settings = settings
        self.rng = rng
        self.occluder = occluder
        self.log = FaultLog()
        self._history: deque[Observation] = deque(maxlen=int(settings.latency_frames) + 1)
        self._delivered: Observation | None = None
        self._hidden = False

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
        """Forwarded unchanged: faults affect the measurement only."""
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
            if hide:
                self.occluder.occlude(st.occlude_mark)
            else:
                self.occluder.reveal(st.occlude_mark)
        self._hidden = hide
        return hide

    def _measure(self, k: int) -> Observation:
        hidden = self._set_occlusion(k)
        obs = self.plant.observe()
        if not hidden:
            return obs
        self.log.occluded.append(k)
        st = self.settings
        j = st.occlude_mark
        feats = np.array(obs.features, dtype=float, copy=True)
        lost = obs.lost
        if self.occluder is None and 0 <= j < feats.shape[0]:
            feats[j] = np.nan
            blank = f"mark {j} not measured"
            lost = blank if lost is None else f"{lost}; {blank}"
        if lost is not None:
            lost = f"{lost} ({st.describe_occlusion()})"
        return Observation(features=feats, lost=lost, image=obs.image)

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
            self.occluder.reveal(self.settings.occlude_mark)
        self._hidden = False


__all__ = ["FaultLog", "FaultSettings", "FaultyPlant", "Occluder"]
