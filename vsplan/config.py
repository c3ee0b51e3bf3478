"""Experiment configuration: pydantic models of the TOML files under ``configs/``.

Every model forbids unknown keys, so a typo is an error that names the field. Units are in the key names
(``_m``, ``_mm``, ``_deg``, ``_px``, ``_s``, ``_hz``); inside vsplan everything is converted to SI.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from vsplan.scenarios import PAPER_THETAU_DEG


class ConfigError(ValueError):
    """A configuration file or value that vsplan refuses; the message names the file and the field."""


Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class CameraConfig(_Model):
    """The simulated (true) camera."""

    width: Annotated[int, Field(gt=0)] = 640
    height: Annotated[int, Field(gt=0)] = 480
    fx: Positive = 800.0
    fy: Positive = 800.0
    u0: Finite | None = None  #: default: width / 2
    v0: Finite | None = None  #: default: height / 2

    @model_validator(mode="after")
    def _principal_point_inside(self) -> CameraConfig:
        u0 = self.width / 2 if self.u0 is None else self.u0
        v0 = self.height / 2 if self.v0 is None else self.v0
        if not (0 < u0 < self.width and 0 < v0 < self.height):
            raise ValueError(f"principal point ({u0}, {v0}) must lie inside the {self.width}x{self.height} image")
        return self

    @property
    def principal_point(self) -> tuple[float, float]:
        """``(u0, v0)`` in pixels."""
        return (self.width / 2 if self.u0 is None else self.u0, self.height / 2 if self.v0 is None else self.v0)


class HandEyeConfig(_Model):
    """``eMc``: camera optical frame in the flange frame."""

    translation_m: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.05)
    rpy_deg: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    #: Optional full 4x4 matrix (row-major); overrides translation/rpy. Checked to be rigid.
    matrix: list[list[Finite]] | None = None

    @field_validator("matrix")
    @classmethod
    def _rigid(cls, v):
        if v is not None:
            from vsplan.geometry import NotRigidError, check_rigid

            try:
                check_rigid(v, "matrix")
            except NotRigidError as err:
                raise ValueError(str(err).removeprefix("matrix: ")) from None
        return v


class SceneConfig(_Model):
    """Robot, target and the displacement between the initial and desired camera poses."""

    robot: Literal["gantry", "xarm6", "panda"] = "gantry"
    #: Side of the square target (m), used when ``marks_m`` is not given.
    target_side_m: Positive = 0.15
    #: Explicit mark centres in the target plane (object frame, metres), N >= 4.
    marks_m: list[tuple[Finite, Finite]] | None = None
    disk_radius_m: Positive = 0.012
    #: Distance of the target plane to the goal camera along its optical axis (the true d*).
    goal_distance_m: Positive = 0.4
    #: Tilt of the plate w.r.t. the goal camera's image plane (deg, about the x and y axes of the target).
    target_tilt_deg: tuple[Finite, Finite] = (0.0, 0.0)
    #: The paper's displacement: gMi = [exp(u theta) | -t].
    displacement_t_mm: tuple[Finite, Finite, Finite] = (300.0, 550.0, 120.0)
    displacement_thetau_deg: tuple[Finite, Finite, Finite] = PAPER_THETAU_DEG
    hand_eye: HandEyeConfig = HandEyeConfig()

    @field_validator("marks_m")
    @classmethod
    def _at_least_four(cls, v):
        if v is not None and len(v) < 4:
            raise ValueError(f"at least 4 marks are needed, got {len(v)}")
        return v


class SimConfig(_Model):
    """How the simulator moves the robot (:class:`vsplan.sim.robots.Robot`)."""

    #: ``dynamic``: PyBullet velocity motors with the URDF's effort and velocity limits, >= 240 Hz physics,
    #: gravity on; ``kinematic``: joints integrated exactly. Default: dynamic for the arms, kinematic for the
    #: gantry (:meth:`ExperimentConfig.actuation`).
    actuation: Literal["dynamic", "kinematic"] | None = None


class CalibrateConfig(_Model):
    """Camera and hand-eye calibration in the simulator, then the injected errors of the experiment."""

    #: ``estimate``: cv2.calibrateCamera + cv2.calibrateHandEye on rendered pattern views;
    #: ``true``: skip estimation, start from the true intrinsics and eMc (errors are still injected).
    source: Literal["estimate", "true"] = "estimate"
    n_poses: Annotated[int, Field(ge=15)] = 15
    pattern: Literal["chessboard"] = "chessboard"
    pattern_cols: Annotated[int, Field(ge=3)] = 7
    pattern_rows: Annotated[int, Field(ge=3)] = 5
    square_m: Positive = 0.03
    #: Relative error put on fx, fy, u0, v0 (0.2 = the paper's +20 %).
    intrinsics_error: Annotated[float, Field(gt=-0.9, lt=5.0, allow_inf_nan=False)] = 0.0
    #: Relative error on the d* estimate given to the planar planner and the servo.
    d_star_error: Annotated[float, Field(gt=-0.9, lt=5.0, allow_inf_nan=False)] = 0.0


class PlanConfig(_Model):
    """Planner (sec. 2 / sec. 3); ``method = "none"`` for the classical baselines."""

    method: Literal["known_target", "planar_target", "none"] = "known_target"
    #: Influence distance of the barrier (Eq. 3, px). It acts on the mark centres, so it must exceed the marks'
    #: image radius (~20 px for the paper's disks at 640x480) plus the tracking error, and stay below the
    #: desired image's margin (else the goal lies inside the barrier). Default: 50 px per 640 px of width.
    alpha_px: Positive | None = None
    repulsion: bool = True
    attractive_gain: Positive = 1.0
    repulsive_gain: NonNegative = 1.0
    step: Positive = 0.002
    max_iterations: Annotated[int, Field(ge=1)] = 5000
    stall_window: Annotated[int, Field(ge=2)] = 200

    def alpha(self, width: int) -> float:
        """``alpha_px``, or its default for an image ``width`` px wide."""
        return self.alpha_px if self.alpha_px is not None else 50.0 * width / 640.0


ServoMethod = Literal["tracking", "ibvs_current", "ibvs_desired", "ibvs_mean", "pbvs", "vs25d"]


class ServoConfig(_Model):
    """Closed loop (sec. 4) or a classical baseline; see :class:`vsplan.servo.runner.ExperimentSettings`."""

    method: ServoMethod = "tracking"
    #: Gain lambda (1/s); default: 8 for tracking, 0.5 for the regulators (measured, see ExperimentSettings).
    gain: Positive | None = None
    #: Gain on the constant final reference after the planned path ends (the paper's "small gain").
    final_gain: Positive = 1.5
    #: Feed-forward of the tracking law: "backward" is the paper's (s*_k - s*_{k-1})/dt, which lags one
    #: period; "forward" (s*_{k+1} - s*_k)/dt is the motion over the period the twist is applied.
    feedforward: Literal["forward", "backward", "none"] = "forward"
    rate_hz: Positive = 25.0
    substeps: Annotated[int, Field(ge=1)] = 4
    max_time_s: Positive = 60.0
    #: Reference timing: image speed of the fastest planned point (px/s); default 0.25 image widths/s.
    max_speed_px_s: Positive | None = None
    #: ... or seconds of reference per plan step (the paper's one step per period is 1/rate_hz).
    plan_dt_s: Positive | None = None
    #: Depths in L(s, Z) of IBVS with the current / mean interaction matrix: "desired" or "true".
    ibvs_depth: Literal["desired", "true"] = "desired"
    convergence_px: Positive = 0.5
    convergence_translation_mm: Positive = 2.0
    convergence_rotation_deg: Positive = 0.2
    max_distance_m: Positive = 5.0
    #: Damping of the damped-least-squares inverse of the robot Jacobian.
    dls_damping: NonNegative = 1e-3
    #: Tracking gate (px per frame); default 15 px at 320 px width, scaled with the image width.
    gate_px: Positive | None = None

    @model_validator(mode="after")
    def _one_timing(self) -> ServoConfig:
        if self.max_speed_px_s is not None and self.plan_dt_s is not None:
            raise ValueError("give servo.max_speed_px_s or servo.plan_dt_s, not both")
        return self


class FaultsConfig(_Model):
    """Fault injection in the servo loop (all off by default); see :mod:`vsplan.servo.faults`.

    The faults change what the controller is given, never the motion or the ground truth the convergence
    rule checks, so a faulty run converges or ends with a named outcome.
    """

    #: Gaussian noise on every measured centroid coordinate (px, standard deviation).
    pixel_noise_px: NonNegative = 0.0
    #: Probability that a frame's measurement is not delivered: the controller reuses the previous one.
    drop_fraction: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = 0.0
    #: The controller is given the measurement of ``latency_frames`` frames ago.
    latency_frames: Annotated[int, Field(ge=0, le=10)] = 0
    #: Mark (model order) hidden by a dark disk in the scene during ``occlude_frames`` frames from
    #: ``occlude_start_frame``; -1 = none. vsplan does not re-acquire a lost mark: the run ends
    #: ``feature_lost`` with the occlusion named.
    occlude_mark: Annotated[int, Field(ge=-1)] = -1
    occlude_start_frame: Annotated[int, Field(ge=0)] = 0
    occlude_frames: Annotated[int, Field(ge=0)] = 0

    @model_validator(mode="after")
    def _occlusion_window(self) -> FaultsConfig:
        if self.occlude_mark >= 0 and self.occlude_frames == 0:
            raise ValueError("occlude_mark is set but occlude_frames = 0: give the number of occluded frames")
        return self


class LoggingConfig(_Model):
    """What the servo stage writes besides its state."""

    #: Write /camera/image every ``image_every`` frames (JPEG); 0 = never.
    image_every: Annotated[int, Field(ge=0)] = 1
    jpeg_quality: Annotated[int, Field(ge=10, le=100)] = 80
    flush_interval_s: Positive = 1.0


class ExperimentConfig(_Model):
    """A whole experiment: one TOML file for calibrate -> plan -> servo -> analyze."""

    name: str = "experiment"
    seed: Annotated[int, Field(ge=0)] = 0
    camera: CameraConfig = CameraConfig()
    scene: SceneConfig = SceneConfig()
    sim: SimConfig = SimConfig()
    calibrate: CalibrateConfig = CalibrateConfig()
    plan: PlanConfig = PlanConfig()
    servo: ServoConfig = ServoConfig()
    faults: FaultsConfig = FaultsConfig()
    logging: LoggingConfig = LoggingConfig()

    @property
    def actuation(self) -> Literal["dynamic", "kinematic"]:
        """``sim.actuation``, or its default for ``scene.robot`` (dynamic for an arm, kinematic for the gantry)."""
        if self.sim.actuation is not None:
            return self.sim.actuation
        return "kinematic" if self.scene.robot == "gantry" else "dynamic"

    @model_validator(mode="after")
    def _consistent(self) -> ExperimentConfig:
        n_marks = 4 if self.scene.marks_m is None else len(self.scene.marks_m)
        if self.faults.occlude_mark >= n_marks:
            raise ValueError(f"faults.occlude_mark = {self.faults.occlude_mark}: the target has {n_marks} marks")
        if self.servo.method == "tracking" and self.plan.method == "none":
            raise ValueError("servo.method = 'tracking' needs a plan: set plan.method to known_target or planar_target")
        if self.servo.method != "tracking" and self.plan.method != "none":
            raise ValueError(
                f"servo.method = {self.servo.method!r} is a baseline without a plan: set plan.method = 'none'"
            )
        return self


def format_validation_error(err: ValidationError, source: str) -> str:
    """One line naming ``source``, the dotted field and what is wrong (the first of pydantic's errors)."""
    first = err.errors()[0]
    loc = ".".join(str(x) for x in first["loc"] if not str(x).startswith("function-")) or "<root>"
    msg = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
    value = first.get("input")
    shown = "" if first["type"] == "extra_forbidden" or isinstance(value, dict) else f" (got {value!r})"
    more = f" [+{len(err.errors()) - 1} more]" if len(err.errors()) > 1 else ""
    return f"{source}: {loc}: {msg}{shown}{more}"


def reject_nan(obj: Any, path: str, source: str) -> None:
    """TOML allows ``nan``/``inf``; pydantic's allow_inf_nan catches floats, this catches them everywhere."""
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ConfigError(f"{source}: {path}: must be a finite number (got {obj})")
    if isinstance(obj, dict):
        for k, v in obj.items():
            reject_nan(v, f"{path}.{k}" if path else k, source)
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            reject_nan(v, f"{path}[{i}]", source)


M = TypeVar("M", bound=BaseModel)


def validate_model(model: type[M], data: dict[str, Any], source: str) -> M:
    """Validate ``data`` into ``model``; :class:`ConfigError` names ``source`` and the bad field."""
    reject_nan(data, "", source)
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None


def read_toml(path: str | Path, overrides: dict[str, Any] | None = None, what: str = "config") -> dict[str, Any]:
    """Read a TOML file and apply dotted ``overrides`` (``{"servo.gain": 0.3}``); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: {what} file not found")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    for key, value in (overrides or {}).items():
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {key}: {part} is not a table")
        node[parts[-1]] = value
    return data


def config_from_dict(data: dict[str, Any], source: str = "<config>") -> ExperimentConfig:
    """Validate a dict into an :class:`ExperimentConfig`; :class:`ConfigError` names the bad field."""
    return validate_model(ExperimentConfig, data, source)


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> ExperimentConfig:
    """Read and validate a TOML experiment config, then apply dotted ``overrides`` (``{"servo.gain": 0.3}``).

    Raises
    ------
    ConfigError
        Missing or unreadable file, TOML syntax error, unknown key, wrong type, out-of-range value.
    """
    return config_from_dict(read_toml(path, overrides), str(path))


def config_to_dict(cfg: ExperimentConfig) -> dict[str, Any]:
    """The resolved config as plain JSON-able data (for the MCAP metadata record)."""
    return cfg.model_dump(mode="json")
