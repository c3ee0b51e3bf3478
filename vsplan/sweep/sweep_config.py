"""The sweep configuration: a pydantic model of the TOML files under ``configs/sweeps/``.

A sweep draws ``trials`` scenarios (initial camera displacement, target, calibration errors, pixel
noise) and runs every method of ``methods`` on each. Every scalar that can vary is a
:class:`Dist`: a bare number (fixed), ``{ range = [lo, hi] }`` (uniform) or ``{ levels = [a, b, ...] }``
(one of the levels, each equally likely)::

    name = "rotation_90_180"
    trials = 1000
    methods = ["planned_known", "ibvs_desired", "pbvs"]

    [displacement]
    rotation_deg = { range = [90, 180] }    # angle of gRi, about a uniformly random axis
    translation_mm = { range = [0, 400] }   # |t|, uniformly random direction; gMi = [exp(u theta) | -t]

    [calibrate]
    intrinsics_error = { levels = [0.0, 0.2, 0.4] }

The sections a sweep shares with an experiment are the experiment's models (:mod:`vsplan.config`), with
the same keys, units, validation and defaults: ``[camera]`` (:class:`~vsplan.config.CameraConfig`),
``[plan]`` (:class:`~vsplan.config.PlannerConfig`), ``[servo]`` (:class:`~vsplan.config.ServoConfig`);
``[calibrate]`` and ``[faults]`` have the keys of :class:`~vsplan.config.CalibrationErrorConfig` and
:class:`~vsplan.config.FaultsConfig` with a distribution allowed where a value is drawn per trial (checked
against the experiment field's bounds). What only a sweep has: ``[displacement]`` and ``[target]`` (the
scenario distributions), ``[acceptance]``, ``[rendered]``, and the per-trial hand-eye error and
intrinsics error model in ``[calibrate]``.

Unknown keys are refused and every error names its field (:class:`vsplan.errors.ConfigError`). Units are
in the key names; inside vsplan everything is SI.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, BeforeValidator, Field, field_validator, model_validator

from vsplan.cases import PAPER_THETAU_DEG, PAPER_TRANSLATION_M
from vsplan.config import (
    CalibrationErrorConfig,
    CameraConfig,
    FaultsConfig,
    Finite,
    NonNegative,
    PlannerConfig,
    Positive,
    SensorConfig,
    ServoConfig,
    TargetConfig,
    _Model,
    read_toml,
    validate_model,
)
from vsplan.methods import BUILTIN_METHODS, method_names

#: The built-in methods a sweep can compare, in report order (entry points add theirs, :mod:`vsplan.methods`).
ALL_METHODS: tuple[str, ...] = tuple(m.name for m in BUILTIN_METHODS)

Vec3 = tuple[Finite, Finite, Finite]


def _number_to_value(v: Any) -> Any:
    """A bare number means a fixed value: ``30`` is ``{ value = 30 }``."""
    if isinstance(v, int | float) and not isinstance(v, bool):
        return {"value": v}
    return v


class _DistBase(_Model):
    """Exactly one of ``value``, ``range``, ``levels``."""

    @model_validator(mode="after")
    def _exactly_one(self) -> _DistBase:
        given = [k for k in ("value", "range", "levels") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of value, range, levels (got {given or 'none'})")
        if self.range is not None and self.range[0] > self.range[1]:
            raise ValueError(f"range must be [low, high] with low <= high, got {list(self.range)}")
        if self.levels is not None and len(self.levels) == 0:
            raise ValueError("levels must not be empty")
        return self

    def bounds(self) -> tuple[float, float]:
        """Smallest and largest value the distribution can give."""
        if self.value is not None:
            return (self.value, self.value)
        if self.range is not None:
            return (self.range[0], self.range[1])
        return (min(self.levels), max(self.levels))

    @property
    def is_fixed(self) -> bool:
        """Whether every draw gives the same value."""
        lo, hi = self.bounds()
        return lo == hi


class _Dist(_DistBase):
    value: Finite | None = None
    range: tuple[Finite, Finite] | None = None
    levels: list[Finite] | None = None

    def sample(self, rng: np.random.Generator) -> float:
        """One draw. A fixed value consumes no random number; a range or levels consume one."""
        if self.value is not None:
            return float(self.value)
        if self.range is not None:
            return float(rng.uniform(self.range[0], self.range[1]))
        return float(self.levels[int(rng.integers(len(self.levels)))])


class _IntDist(_DistBase):
    value: int | None = None
    range: tuple[int, int] | None = None
    levels: list[int] | None = None

    def sample(self, rng: np.random.Generator) -> int:
        """One draw (a range is inclusive at both ends)."""
        if self.value is not None:
            return int(self.value)
        if self.range is not None:
            return int(rng.integers(self.range[0], self.range[1] + 1))
        return int(self.levels[int(rng.integers(len(self.levels)))])


#: A real-valued distribution: a number, ``{ value = x }``, ``{ range = [lo, hi] }`` or ``{ levels = [...] }``.
Dist = Annotated[_Dist, BeforeValidator(_number_to_value)]
#: The same for integers (ranges inclusive).
IntDist = Annotated[_IntDist, BeforeValidator(_number_to_value)]


def _within(d: _DistBase, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> _DistBase:
    a, b = d.bounds()
    bad_lo = a <= lo if lo_open else a < lo
    bad_hi = b >= hi if hi_open else b > hi
    if bad_lo or bad_hi:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        raise ValueError(f"values must lie in {left}{lo:g}, {hi:g}{right}, got {a:g} .. {b:g}")
    return d


def _field_bounds(model: type[BaseModel], name: str) -> tuple[float, float, bool, bool]:
    """``(lo, hi, lo_open, hi_open)`` of a scalar field of an experiment model (its pydantic constraints)."""
    lo, hi, lo_open, hi_open = -math.inf, math.inf, False, False
    for c in model.model_fields[name].metadata:
        if getattr(c, "gt", None) is not None:
            lo, lo_open = float(c.gt), True
        if getattr(c, "ge", None) is not None:
            lo, lo_open = float(c.ge), False
        if getattr(c, "lt", None) is not None:
            hi, hi_open = float(c.lt), True
        if getattr(c, "le", None) is not None:
            hi, hi_open = float(c.le), False
    return lo, hi, lo_open, hi_open


def _as_field(model: type[BaseModel], name: str) -> Any:
    """A validator of a distribution whose every value must be a valid ``model.name`` (same bounds)."""

    def check(cls: type, v: _DistBase) -> _DistBase:
        lo, hi, lo_open, hi_open = _field_bounds(model, name)
        return _within(v, lo, hi, lo_open=lo_open, hi_open=hi_open)

    return check


def _default(model: type[BaseModel], name: str) -> Any:
    """The experiment model's default of ``name`` (one default per setting)."""
    return model.model_fields[name].default


def _registered(name: str) -> str:
    """A method of the registry (built-in or entry point, :mod:`vsplan.methods`)."""
    known = method_names()
    if name not in known:
        raise ValueError(f"unknown method {name!r}; registered: {', '.join(known)}")
    return name


def _unit_vector(v: Any) -> Any:
    if isinstance(v, tuple) and math.sqrt(sum(x * x for x in v)) < 1e-12:
        raise ValueError("a direction vector must not be zero")
    return v


class DisplacementSpec(_Model):
    """Initial camera pose in the goal camera frame, ``gMi = [exp([u theta]_x) | -t]`` (docs/paper_case.md).

    Rotation: ``thetau_deg`` (fixed vector) or ``rotation_deg`` (angle distribution) about ``axis``
    (``"random"``: uniform on the sphere, or a fixed vector). Translation: ``t_mm`` (fixed vector) or
    ``translation_mm`` (norm distribution) along ``direction`` (``"random"`` or a vector). With neither, the
    paper's displacement: ``u theta = (28, 78, 147)`` deg, ``t = (300, 550, 120)`` mm.
    """

    #: Fixed u theta of gRi (deg), or ...
    thetau_deg: Vec3 | None = None
    #: ... the rotation angle (deg, within [0, 180]) ...
    rotation_deg: Dist | None = None
    #: ... about this axis ("random": uniform on the sphere).
    axis: Literal["random"] | Vec3 = "random"
    #: Fixed t (mm), or ...
    t_mm: Vec3 | None = None
    #: ... the norm of t (mm, within [0, 5000]) ...
    translation_mm: Dist | None = None
    #: ... along this direction ("random": uniform on the sphere).
    direction: Literal["random"] | Vec3 = "random"

    @field_validator("rotation_deg")
    @classmethod
    def _angle(cls, v: _Dist | None) -> _Dist | None:
        return v if v is None else _within(v, 0.0, 180.0)

    @field_validator("translation_mm")
    @classmethod
    def _norm(cls, v: _Dist | None) -> _Dist | None:
        return v if v is None else _within(v, 0.0, 5000.0)

    @field_validator("axis", "direction")
    @classmethod
    def _nonzero(cls, v: Any) -> Any:
        return _unit_vector(v)

    @model_validator(mode="after")
    def _one_of_each(self) -> DisplacementSpec:
        if self.thetau_deg is not None and self.rotation_deg is not None:
            raise ValueError("give thetau_deg (fixed rotation) or rotation_deg (angle distribution), not both")
        if self.t_mm is not None and self.translation_mm is not None:
            raise ValueError("give t_mm (fixed translation) or translation_mm (norm distribution), not both")
        if self.thetau_deg is not None and self.axis != "random":
            raise ValueError("axis goes with rotation_deg; thetau_deg already fixes the axis")
        if self.t_mm is not None and self.direction != "random":
            raise ValueError("direction goes with translation_mm; t_mm already fixes the direction")
        if self.thetau_deg is not None and np.linalg.norm(self.thetau_deg) > 180.0 + 1e-9:
            raise ValueError(f"|thetau_deg| must be <= 180, got {np.linalg.norm(self.thetau_deg):.2f}")
        return self

    @property
    def fixed_thetau_deg(self) -> tuple[float, float, float] | None:
        """The fixed ``u theta`` (deg), if any (the paper's when no rotation is given)."""
        if self.thetau_deg is not None:
            return self.thetau_deg
        return PAPER_THETAU_DEG if self.rotation_deg is None else None

    @property
    def fixed_t_mm(self) -> tuple[float, float, float] | None:
        """The fixed ``t`` (mm), if any (the paper's when no translation is given)."""
        if self.t_mm is not None:
            return self.t_mm
        return tuple(1e3 * x for x in PAPER_TRANSLATION_M) if self.translation_mm is None else None


class TargetSpec(TargetConfig):
    """The planar target: a square of marks (+ extra random coplanar marks) in front of the goal camera.

    What it looks like is the experiment's ``[target]`` (:class:`~vsplan.config.TargetConfig`: ``kind``,
    the marker's ``dictionary``, ``marker_id``, ``quiet_zone_modules``); a ``kind = "aruco"`` marker's side is
    ``side_mm`` and its corners are the square's marks (``extra_marks = 0``).

    The target frame's origin is the square's centre; its pose in the goal camera is
    ``gMo = [R_tilt R_z(yaw) | (offset, distance)]``: ``R_tilt`` turns the plate by ``tilt_deg`` about a
    uniformly random axis in the goal image plane, ``offset_mm`` moves its centre sideways in a random
    direction, ``distance_m`` is its depth along the goal optical axis.
    """

    #: Side of the square of marks (mm, > 0).
    side_mm: Dist = 150.0
    #: Tilt of the plate about a random axis in the goal image plane (deg, within [0, 90); 90 is edge-on).
    tilt_deg: Dist = 0.0
    #: Rotation of the square in its plane (deg, within [-360, 360]).
    yaw_deg: Dist = 0.0
    #: Sideways offset of the square centre from the goal optical axis, random direction (mm).
    offset_mm: Dist = 0.0
    #: Depth of the target centre along the goal optical axis (m, within (0, 10]).
    distance_m: Dist = 0.4
    #: Extra marks drawn uniformly inside the square (not closer than ``min_separation_mm`` to another).
    extra_marks: IntDist = 0
    #: Disk radius of the rendered marks (mm); only the rendered mode draws disks.
    disk_radius_mm: Positive = 12.0
    #: Smallest centre distance between two marks (mm); default three disk radii.
    min_separation_mm: Positive | None = None

    @model_validator(mode="after")
    def _marker_has_four_corners(self) -> TargetSpec:
        if self.kind == "aruco" and self.extra_marks.bounds()[1] > 0:
            raise ValueError("extra_marks: a kind = 'aruco' marker's features are its four corners")
        return self

    @field_validator("side_mm")
    @classmethod
    def _side(cls, v: _Dist) -> _Dist:
        return _within(v, 0.0, 5000.0, lo_open=True)

    @field_validator("tilt_deg")
    @classmethod
    def _tilt(cls, v: _Dist) -> _Dist:
        return _within(v, 0.0, 90.0, hi_open=True)

    @field_validator("yaw_deg")
    @classmethod
    def _yaw(cls, v: _Dist) -> _Dist:
        return _within(v, -360.0, 360.0)

    @field_validator("offset_mm")
    @classmethod
    def _offset(cls, v: _Dist) -> _Dist:
        return _within(v, 0.0, 5000.0)

    @field_validator("distance_m")
    @classmethod
    def _distance(cls, v: _Dist) -> _Dist:
        return _within(v, 0.0, 10.0, lo_open=True)

    @field_validator("extra_marks")
    @classmethod
    def _extra(cls, v: _IntDist) -> _IntDist:
        return _within(v, 0, 64)

    @property
    def separation_m(self) -> float:
        """Smallest mark spacing (m)."""
        mm = 3.0 * self.disk_radius_mm if self.min_separation_mm is None else self.min_separation_mm
        return 1e-3 * mm


class CalibrateSpec(_Model):
    """Errors of what the controllers and planners are told, drawn per trial: the experiment's
    :class:`~vsplan.config.CalibrationErrorConfig` keys, the numbers as distributions (same bounds).

    * ``intrinsics_error`` ``e``: with ``intrinsics_model = "scale"`` (the paper's Fig. 7, the experiment's
      injection) the estimate has ``fx, fy, u0, v0`` all multiplied by ``1 + e``; with ``"independent"``
      each of them by ``1 +/- e`` (random signs).
    * ``d_star_error`` ``e``: ``d*-hat = (1 + e) d*``; the desired depths the regulators use are
      ``(1 + e) Z*``.
    * ``hand_eye_translation_mm`` / ``hand_eye_rotation_deg``: the error of ``eMc-hat`` w.r.t. the true
      ``eMc`` (random direction / axis); the robot maps the commanded camera screw to the flange with
      ``eMc-hat``, so the true camera moves at ``twist_transform(eMc^-1 eMc-hat) T``.
    """

    #: The experiment's calibrate.intrinsics_error (same bounds), drawn per trial.
    intrinsics_error: Dist = _default(CalibrationErrorConfig, "intrinsics_error")
    #: The experiment's calibrate.intrinsics_model.
    intrinsics_model: Literal["scale", "independent"] = _default(CalibrationErrorConfig, "intrinsics_model")
    #: The experiment's calibrate.d_star_error (same bounds), drawn per trial.
    d_star_error: Dist = _default(CalibrationErrorConfig, "d_star_error")
    #: The experiment's calibrate.hand_eye_translation_mm (same bounds), drawn per trial.
    hand_eye_translation_mm: Dist = _default(CalibrationErrorConfig, "hand_eye_translation_mm")
    #: The experiment's calibrate.hand_eye_rotation_deg (same bounds), drawn per trial.
    hand_eye_rotation_deg: Dist = _default(CalibrationErrorConfig, "hand_eye_rotation_deg")

    _intrinsics = field_validator("intrinsics_error")(_as_field(CalibrationErrorConfig, "intrinsics_error"))
    _d_star = field_validator("d_star_error")(_as_field(CalibrationErrorConfig, "d_star_error"))
    _he_t = field_validator("hand_eye_translation_mm")(_as_field(CalibrationErrorConfig, "hand_eye_translation_mm"))
    _he_r = field_validator("hand_eye_rotation_deg")(_as_field(CalibrationErrorConfig, "hand_eye_rotation_deg"))


class FaultsSpec(FaultsConfig):
    """Measurement faults: the experiment's :class:`~vsplan.config.FaultsConfig` (same keys, validation and
    defaults; dropped frames, latency and an occluded mark injected by :class:`vsplan.servo.faults.FaultyPlant`
    in both modes), with ``pixel_noise_px`` drawn per trial.
    """

    #: The experiment's faults.pixel_noise_px (same bounds), drawn per trial.
    pixel_noise_px: Dist = _default(FaultsConfig, "pixel_noise_px")

    _noise = field_validator("pixel_noise_px")(_as_field(FaultsConfig, "pixel_noise_px"))


class AcceptanceSpec(_Model):
    """Which drawn scenarios are kept: every mark in front of both cameras, its disk (radius
    ``target.disk_radius_mm``) at least ``margin_px`` inside both images, both cameras on the marks'
    side of the target plane (the marks are one-sided), and (rendered) no disk seen edge-on (``min_disk_axis_px``).
    A scenario-file row that fails is ``invalid_scenario`` (:mod:`vsplan.sweep.scenarios`)."""

    #: Default: 20 px at 640 pixels wide, scaled with ``camera.width``.
    margin_px: NonNegative | None = None
    #: Every mark at least this far in front of both cameras (m).
    min_depth_m: Positive = 0.05
    #: Rendered mode: every disk's image at least this many pixels across in its narrowest direction (its minor
    #: axis, from ``target.disk_radius_mm``; :func:`vsplan.vision.disk_projection.disk_image_semi_axes`) in both
    #: views: a disk seen nearly edge-on is a line thinner than a pixel that no detector measures (rejection
    #: reason ``edge_on``; projection mode measures exact points and keeps those scenes). 2 px: a blob at least
    #: one pixel thick on either side of its centre line.
    min_disk_axis_px: NonNegative = 2.0
    #: Draws per trial before the sweep gives up (the distributions almost never keep the target in view).
    max_draws: Annotated[int, Field(ge=1)] = 100_000


class ScenariosSpec(_Model):
    """Explicit scenes instead of the random draw (:func:`vsplan.sweep.scenarios.read_scenario_file`).

    ``file``: a CSV or Parquet file, one row per trial (row i = trial i): ``target_rotvec_x/y/z`` (rad) and
    ``target_t_x/y/z`` (m), the target pose ``gMo`` in the goal camera frame (the square in the target's z = 0
    plane, marks at ``(+/-side/2, +/-side/2, 0)``); ``side_m``; optionally ``initial_rotvec_x/y/z``,
    ``initial_t_x/y/z`` for ``gMi`` (otherwise ``[displacement]``). ``[target]`` distributions are then
    unused; ``[calibrate]``, ``[faults]``, the methods and the mode apply as for drawn trials. ``trials``
    defaults to the number of rows. A relative path is relative to the sweep config's directory.
    """

    #: Scenario file (``.csv`` or ``.parquet``); None: draw the scenarios.
    file: str | None = None


class RenderedSpec(_Model):
    """PyBullet settings used when ``mode = "rendered"``."""

    #: The eye-in-hand robot of the rendered mode; the arms run with dynamic actuation and the hand-eye
    #: transform of configs/robots (vsplan.sweep.rendered).
    robot: Literal["gantry", "xarm6", "panda"] = "gantry"
    #: Anti-aliasing: each pixel of a mark is the mean of supersample x supersample samples (a box filter,
    #: as a real pixel integrates light over its area); only the boxes around the disks are rendered at the
    #: higher density (vsplan.sim.mark_regions): ~1.7x the render time at 2 (the whole frame: ~4x).
    #: 1 = one sample per pixel (TinyRenderer's point sampling: ~0.10 px of centroid error).
    #: Default: vsplan.sim.rendering.DEFAULT_SUPERSAMPLE.
    supersample: Annotated[int, Field(ge=1, le=4)] = 2
    #: Render only the windows around the tracked marks while servoing, the rest filled with the background
    #: (vsplan.sim.roi_render): the detector's pixels are the full frame's, so the rows are the same.
    #: Default: vsplan.sim.roi_render.DEFAULT_ROI.
    roi: bool = True


class OccludersSpec(_Model):
    """Random occluders (issue 13, :mod:`vsplan.sweep.occluders`): square plates, each put on the line of sight
    of a random mark from a point of the straight camera path, facing it; projection mode only. The planners
    avoid them when ``plan.occlusion_avoidance`` (the default); a mark whose centre is behind one is lost.
    """

    #: Occluders per trial.
    count: IntDist = 0
    #: Side of each plate (mm).
    size_mm: Dist = 40.0
    #: Where on the straight camera path (0 = initial, 1 = goal camera centre) the line of sight starts.
    path_fraction: Dist = {"range": [0.2, 0.8]}  # type: ignore[assignment]
    #: Where on that line of sight (0 = the mark, 1 = the camera) the plate's centre lies.
    depth_fraction: Dist = {"range": [0.3, 0.7]}  # type: ignore[assignment]

    @field_validator("count")
    @classmethod
    def _count(cls, v: _IntDist) -> _IntDist:
        return _within(v, 0, 10)

    @field_validator("size_mm")
    @classmethod
    def _size(cls, v: _Dist) -> _Dist:
        return _within(v, 0.0, 5000.0, lo_open=True)

    @field_validator("path_fraction", "depth_fraction")
    @classmethod
    def _fraction(cls, v: _Dist) -> _Dist:
        return _within(v, 0.0, 1.0, lo_open=True, hi_open=True)


class SweepConfig(_Model):
    """A whole sweep (one TOML file)."""

    #: Name of the sweep (in the report).
    name: str = "sweep"
    #: The sweep seed: trial i draws from SeedSequence(seed, spawn_key=(i, stream)).
    seed: Annotated[int, Field(ge=0)] = 0
    #: Number of scenarios drawn (each runs every method).
    trials: Annotated[int, Field(ge=1, le=10_000_000)] = 100
    #: ``"projection"``: free-flying camera, exact projections (:class:`~vsplan.servo.projection.ProjectionPlant`);
    #: ``"rendered"``: the PyBullet eye-in-hand robot, rendered images and blob tracking.
    mode: Literal["projection", "rendered"] = "projection"
    #: Methods of the registry (:mod:`vsplan.methods`, entry points included), in report order.
    methods: list[Annotated[str, AfterValidator(_registered)]] = Field(default_factory=lambda: list(ALL_METHODS))
    #: Trials per Dask task (default: chosen from the number of trials and workers).
    batch_size: Annotated[int, Field(ge=1)] | None = None
    camera: CameraConfig = CameraConfig()
    displacement: DisplacementSpec = DisplacementSpec()
    target: TargetSpec = TargetSpec()
    calibrate: CalibrateSpec = CalibrateSpec()
    faults: FaultsSpec = FaultsSpec()
    acceptance: AcceptanceSpec = AcceptanceSpec()
    servo: ServoConfig = ServoConfig()
    plan: PlannerConfig = PlannerConfig()
    rendered: RenderedSpec = RenderedSpec()
    #: The rendered camera's sensor model (rendered mode only; the experiment's ``[sensor]`` keys).
    sensor: SensorConfig = SensorConfig()
    scenarios: ScenariosSpec = ScenariosSpec()
    occluders: OccludersSpec = OccludersSpec()

    @model_validator(mode="after")
    def _joint_limits_need_an_arm(self):
        if self.plan.joint_limit_gain > 0 and (self.mode != "rendered" or self.rendered.robot == "gantry"):
            raise ValueError("plan.joint_limit_gain: the joint-limit potential needs an arm's joints: mode = "
                             '"rendered" with rendered.robot = "xarm6" or "panda"')  # fmt: skip
        return self

    @model_validator(mode="after")
    def _marker_has_no_disk_to_hide(self):
        if self.mode == "rendered" and self.target.kind == "aruco" and self.faults.occluded_marks:
            raise ValueError("faults.occlude_mark hides a disk; a target.kind = 'aruco' marker has none")
        return self

    @model_validator(mode="after")
    def _occluders_in_projection(self):
        if self.mode != "projection" and self.occluders.count.bounds()[1] > 0:
            raise ValueError("occluders.count: random occluders are available in projection mode only")
        return self

    @field_validator("methods")
    @classmethod
    def _methods(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("at least one method is needed")

        dup = sorted({m for m in v if v.count(m) > 1})
        if dup:
            raise ValueError(f"methods listed twice: {dup}")
        return v

    @property
    def margin_px(self) -> float:
        """Acceptance margin (px) actually used."""
        m = self.acceptance.margin_px
        return 20.0 * self.camera.width / 640.0 if m is None else float(m)

    @property
    def alpha_px(self) -> float:
        """Planner influence distance (px) actually used."""
        return self.plan.alpha(self.camera.width)

    def fingerprint(self) -> dict[str, Any]:
        """Everything that determines a trial's rows: the config without ``trials`` and ``batch_size``.

        Two configs with the same fingerprint give the same row for every trial index, so a sweep can be
        resumed or extended to more trials in the same output directory.
        """
        data = self.model_dump(mode="json")
        data.pop("trials")
        data.pop("batch_size")
        if self.scenarios.file is not None:  # the file's content, not only its name, makes the rows
            try:
                digest = hashlib.sha256(Path(self.scenarios.file).read_bytes()).hexdigest()
            except OSError:
                digest = "unreadable"
            data["scenarios"]["sha256"] = digest
        return data


def sweep_config_from_dict(data: dict[str, Any], source: str = "<sweep config>") -> SweepConfig:
    """Validate a dict into a :class:`SweepConfig`.

    Raises
    ------
    ConfigError
        Unknown key, wrong type or out-of-range value; the message names ``source`` and the field.
    """
    return validate_model(SweepConfig, data, source)


def load_sweep_config(path: str | Path, overrides: dict[str, Any] | None = None) -> SweepConfig:
    """Read and validate a sweep TOML file, then apply dotted ``overrides`` (``{"trials": 10}``).

    Raises
    ------
    ConfigError
        Missing or unreadable file, TOML syntax error, unknown key, wrong type, out-of-range value.
    """
    cfg = sweep_config_from_dict(read_toml(path, overrides, what="sweep config"), str(path))
    scen = cfg.scenarios.file
    if scen is not None and not Path(scen).is_absolute():  # relative to the config file's directory
        cfg = cfg.model_copy(update={"scenarios": ScenariosSpec(file=str(Path(path).parent / scen))})
    return cfg
