"""Configuration: pydantic models of the TOML files under ``configs/`` -- the one settings model of vsplan.

An experiment (``vsplan run``, ``configs/paper``) and a sweep (``vsplan sweep``, ``configs/sweeps``,
:mod:`vsplan.sweep.sweep_config`) share the sections defined here, with the same keys, units, validation and
defaults: ``[camera]`` (:class:`CameraConfig`), the planner (:class:`PlannerConfig`, the experiment's
``[plan]`` adds ``method``), the closed loop (:class:`ServoConfig`, the experiment's ``[servo]`` adds
``method``), the calibration errors (:class:`CalibrationErrorConfig`) and the faults (:class:`FaultsConfig`).
A sweep only turns some scalars into distributions and adds its acceptance rule. The library's defaults
are these: the planner's come from :class:`vsplan.planning.PlannerOptions` (read here, never restated),
the closed loop's are :class:`ServoConfig`'s (:class:`vsplan.servo.loop.ServoSettings` takes its defaults
from it). ``tests/test_settings_defaults.py`` holds the three equal; ``docs/config.md`` is generated from
these models (``python -m vsplan.config_doc``).

Every model forbids unknown keys, so a typo is an error that names the field. Units are in the key names
(``_m``, ``_mm``, ``_deg``, ``_px``, ``_s``, ``_hz``); inside vsplan everything is converted to SI.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from vsplan.camera import Intrinsics
from vsplan.cases import PAPER_THETAU_DEG
from vsplan.control.base import FINAL_GAIN, REGULATOR_GAIN, TRACKING_GAIN, default_integral_gain
from vsplan.errors import ConfigError
from vsplan.planning.core import PlannerOptions, default_alpha
from vsplan.planning.global_search import SearchOptions
from vsplan.planning.occlusion import box_vertices, occluder_pose

#: The planner's defaults (:class:`vsplan.planning.PlannerOptions`); the config models read theirs from it.
_PLANNER = PlannerOptions()
_SEARCH = SearchOptions()


Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


def _refuse_renamed(key: str, value: object, renamed: dict[str, str], allowed: tuple[str, ...]) -> object:
    """Refuse a renamed enum value (old names TOML retyped: an unquoted ``true`` is a boolean), naming the new."""
    old = "true" if value is True else value
    if isinstance(old, str) and old in renamed:
        raise ValueError(
            f"{key} = {old!r} was renamed {renamed[old]!r} (a bare true is a TOML boolean); "
            f"use one of {', '.join(repr(a) for a in allowed)}"
        )
    return value


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


def default_focal_px(width: int) -> float:
    """Focal length (px) when ``camera.fx`` / ``fy`` are not given: 800 px per 640 px of width.

    The paper case's field of view at every image size (800 px at 640x480, 400 px at 320x240).
    """
    return 800.0 * width / 640.0


class CameraConfig(_Model):
    """The simulated (true) camera; the estimate differs by the calibration errors."""

    #: Image width (px).
    width: Annotated[int, Field(gt=0)] = 640
    #: Image height (px).
    height: Annotated[int, Field(gt=0)] = 480
    #: Focal lengths (px); default ``800 * width / 640`` (the paper case's field of view at any size).
    fx: Positive | None = None
    #: Default: ``800 * width / 640``.
    fy: Positive | None = None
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

    @property
    def focal_px(self) -> tuple[float, float]:
        """``(fx, fy)`` in pixels (defaults resolved)."""
        f = default_focal_px(self.width)
        return (f if self.fx is None else float(self.fx), f if self.fy is None else float(self.fy))

    def intrinsics(self) -> Intrinsics:
        """The true camera as :class:`~vsplan.camera.Intrinsics` (px)."""
        (fx, fy), (u0, v0) = self.focal_px, self.principal_point
        return Intrinsics(fx, fy, float(u0), float(v0), int(self.width), int(self.height))


class HandEyeConfig(_Model):
    """``eMc``: camera optical frame in the flange frame."""

    #: Position of the camera in the flange frame (m).
    translation_m: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.05)
    #: Orientation of the camera in the flange frame: roll, pitch, yaw about x, y, z (deg).
    rpy_deg: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    #: Optional full 4x4 matrix (row-major); overrides translation/rpy. Checked to be rigid.
    matrix: list[list[Finite]] | None = None

    @field_validator("matrix")
    @classmethod
    def _rigid(cls, v):
        if v is not None:
            from vsplan.errors import NotRigidError
            from vsplan.geometry import check_rigid

            try:
                check_rigid(v, "matrix")
            except NotRigidError as err:
                raise ValueError(str(err).removeprefix("matrix: ")) from None
        return v


class OccluderConfig(_Model):
    """A scene occluder (:mod:`vsplan.sim.occluder`): a dark box or plate, posed in the **target frame**.

    The target frame's z axis points away from the camera (docs/paper_case.md), so an occluder between the
    camera and the target has ``position_m[2] < 0``.
    """

    #: "box" (``size_m[2] > 0``) or "plate" (``size_m[2] = 0``; rendered 1 mm thick).
    kind: Literal["box", "plate"] = "box"
    #: Centre in the target frame (m).
    position_m: tuple[Finite, Finite, Finite]
    #: Orientation in the target frame, roll-pitch-yaw (deg): R = Rz(yaw) Ry(pitch) Rx(roll).
    rpy_deg: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    #: Side lengths along its own x, y, z axes (m).
    size_m: tuple[Positive, Positive, NonNegative]

    @model_validator(mode="after")
    def _kind_matches_size(self):
        if (self.kind == "plate") != (self.size_m[2] == 0):
            raise ValueError(f"size_m: a {self.kind} needs size_m[2] {'= 0' if self.kind == 'plate' else '> 0'}")
        return self

    def vertices(self):
        """Vertices (8, 3) (box) or (4, 3) (plate) in the target frame (m)."""
        return box_vertices(self.size_m, occluder_pose(self.position_m, self.rpy_deg))


class SceneConfig(_Model):
    """Robot, target and the displacement between the initial and desired camera poses."""

    #: The eye-in-hand robot carrying the camera (configs/robots, vsplan.sim.robots).
    robot: Literal["gantry", "xarm6", "panda"] = "gantry"
    #: Side of the square target (m), used when ``marks_m`` is not given.
    target_side_m: Positive = 0.15
    #: Explicit mark centres in the target plane (object frame, metres), N >= 4.
    marks_m: list[tuple[Finite, Finite]] | None = None
    #: Radius of the disk marks (m).
    disk_radius_m: Positive = 0.012
    #: Distance of the target plane to the goal camera along its optical axis (the true d*).
    goal_distance_m: Positive = 0.4
    #: Tilt of the plate w.r.t. the goal camera's image plane (deg, about the x and y axes of the target).
    target_tilt_deg: tuple[Finite, Finite] = (0.0, 0.0)
    #: The paper's displacement: gMi = [exp(u theta) | -t].
    displacement_t_mm: tuple[Finite, Finite, Finite] = (300.0, 550.0, 120.0)
    #: ... with u theta of the rotation gRi (deg).
    displacement_thetau_deg: tuple[Finite, Finite, Finite] = PAPER_THETAU_DEG
    hand_eye: HandEyeConfig = HandEyeConfig()
    #: Occluders in the scene ([[scene.occluders]] tables); the planners avoid them (``plan.occlusion_avoidance``).
    occluders: list[OccluderConfig] = []
    #: Robot base position relative to the target (world frame, z up, m); default: the robot's own
    #: (``vsplan.robot_models.ARMS[robot].base_offset``; the gantry is centred between the two camera poses).
    robot_base_m: tuple[Finite, Finite, Finite] | None = None

    @field_validator("marks_m")
    @classmethod
    def _at_least_four(cls, v):
        if v is not None and len(v) < 4:
            raise ValueError(f"at least 4 marks are needed, got {len(v)}")
        return v


#: ``cv2.aruco``'s predefined dictionaries (the ArUco and AprilTag families) and their number of markers
#: (``tests/test_fiducials.py`` holds this table equal to cv2.aruco's).
ARUCO_DICTIONARY_SIZES: dict[str, int] = {
    **{f"DICT_{b}X{b}_{n}": n for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)},
    "DICT_ARUCO_ORIGINAL": 1024, "DICT_APRILTAG_16h5": 30, "DICT_APRILTAG_25h9": 35, "DICT_APRILTAG_36h10": 2320,
    "DICT_APRILTAG_36h11": 587, "DICT_ARUCO_MIP_36h12": 250,
}  # fmt: skip


class TargetConfig(_Model):
    """What the target looks like: white disks (the paper's) or one square fiducial marker.

    ``kind = "aruco"``: a white plate printed with one marker of a ``cv2.aruco`` dictionary (ArUco or AprilTag
    family, :mod:`vsplan.vision.fiducials`), the marker's side the square's (an experiment's
    ``scene.target_side_m``, a sweep's ``target.side_mm``); its four corners are the features (detected by id,
    sub-pixel refined), in the order and at the positions of the disks of the square target.
    """

    #: "disks": white disks on a dark plate, found by thresholding and tracked; "aruco": one fiducial marker.
    kind: Literal["disks", "aruco"] = "disks"
    #: The marker's cv2.aruco dictionary (kind = "aruco"): DICT_{4,5,6,7}X{4,5,6,7}_{50,100,250,1000},
    #: DICT_ARUCO_ORIGINAL, DICT_APRILTAG_16h5 / 25h9 / 36h10 / 36h11, DICT_ARUCO_MIP_36h12.
    dictionary: str = "DICT_4X4_50"
    #: The marker's id in the dictionary.
    marker_id: Annotated[int, Field(ge=0)] = 0
    #: White margin around the marker's black border, in modules (bit cells); the planner keeps the corners
    #: this far inside the image, as it keeps a disk's radius.
    quiet_zone_modules: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = 1.0

    @field_validator("dictionary")
    @classmethod
    def _known_dictionary(cls, v: str) -> str:
        if v not in ARUCO_DICTIONARY_SIZES:
            raise ValueError(f"{v!r} is not a cv2.aruco dictionary; one of {', '.join(ARUCO_DICTIONARY_SIZES)}")
        return v

    @model_validator(mode="after")
    def _known_marker(self) -> TargetConfig:
        n = ARUCO_DICTIONARY_SIZES[self.dictionary]
        if self.marker_id >= n:
            raise ValueError(f"marker_id {self.marker_id} is not in {self.dictionary} (ids 0-{n - 1})")
        return self


class SimConfig(_Model):
    """How the simulator moves the robot (:class:`vsplan.sim.robots.Robot`)."""

    #: ``dynamic``: PyBullet velocity motors with the URDF's effort and velocity limits, >= 240 Hz physics,
    #: gravity on; ``kinematic``: joints integrated exactly. Default: dynamic for the arms, kinematic for the
    #: gantry (:meth:`ExperimentConfig.actuation`).
    actuation: Literal["dynamic", "kinematic"] | None = None
    #: Render only the windows around the tracked marks while servoing without logging the frame's image
    #: (vsplan.sim.roi_render; the detector's pixels are the full frame's). Default:
    #: vsplan.sim.roi_render.DEFAULT_ROI.
    roi: bool = True


class SensorConfig(_Model):
    """The rendered camera's image sensor (:mod:`vsplan.sim.sensor`): photon and read noise, quantization, blur,
    an illumination change. Rendered mode only (``faults.pixel_noise_px`` is projection mode's noise).

    The default is a global-shutter machine-vision camera on the Sony IMX273 (e.g. Basler ace acA1440-220um,
    EMVA 1288: saturation capacity ~10.7 ke-, temporal dark noise ~2.2 e-), streamed as Mono8, exposed so
    that the white marks reach 80 % of the full well. The resulting centroid noise is measured at rest at the
    start of every run (``noise_frames``) and reported (servo.mcap's ``vsplan.sensor`` record, metrics).
    """

    #: Apply the sensor model; false: the renderer's noise-free image.
    enabled: bool = True
    #: Saturation capacity (electrons).
    full_well_e: Positive = 10700.0
    #: Temporal dark (read) noise, standard deviation (electrons).
    read_noise_e: NonNegative = 2.2
    #: Conversion gain (DN per electron); default: the full well at full scale, (2^bit_depth - 1) / full_well_e.
    gain_dn_per_e: Positive | None = None
    #: Bits of the delivered pixel values (1-8; delivered as 8-bit grey levels).
    bit_depth: Annotated[int, Field(ge=1, le=8)] = 8
    #: Electrons of a rendered white pixel as a fraction of the full well (1 puts white at saturation).
    exposure: Annotated[float, Field(gt=0, le=4, allow_inf_nan=False)] = 0.8
    #: Exposure time (s): the extent of the motion blur.
    exposure_time_s: Positive = 0.005
    #: Renders averaged along the camera's motion over the exposure (motion blur); 0 = none.
    motion_blur_samples: Annotated[int, Field(ge=0, le=16)] = 0
    #: Standard deviation of a Gaussian defocus blur (px); 0 = in focus.
    defocus_sigma_px: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)] = 0.0
    #: Illumination change over a run: the scene's light is 1 + a sin(2 pi t / T) (a in [0, 1)).
    illumination_amplitude: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = 0.0
    #: T of the illumination change (s).
    illumination_period_s: Positive = 10.0
    #: Frames observed at rest at the initial pose to measure the centroid noise (px std per mark); 0 = not measured.
    noise_frames: Annotated[int, Field(ge=0, le=1000)] = 20


class CalibrationErrorConfig(_Model):
    """Errors of what the planners and controllers are told (injected after calibration).

    The sweep's ``[calibrate]`` section has these keys as distributions (:mod:`vsplan.sweep.sweep_config`).
    """

    #: Relative error put on fx, fy, u0, v0 (0.2 = the paper's +20 %): the estimate is ``(1 + e)`` times the truth.
    intrinsics_error: Annotated[float, Field(gt=-0.9, lt=5.0, allow_inf_nan=False)] = 0.0
    #: "scale": fx, fy, u0, v0 all times 1 + e (the paper's Fig. 7); "independent": each times 1 +/- e
    #: (random signs, drawn once from the seed).
    intrinsics_model: Literal["scale", "independent"] = "scale"
    #: Relative error on the d* estimate given to the planar planner and the servo: ``d*-hat = (1 + e) d*``.
    d_star_error: Annotated[float, Field(gt=-0.9, lt=5.0, allow_inf_nan=False)] = 0.0
    #: Translation error of the hand-eye estimate eMc-hat, random direction (mm): the robot maps the commanded
    #: camera screw to the flange with eMc-hat, so the true camera moves at twist_transform(eMc^-1 eMc-hat) T.
    hand_eye_translation_mm: Annotated[float, Field(ge=0, le=1000, allow_inf_nan=False)] = 0.0
    #: Rotation error of eMc-hat, random axis (deg).
    hand_eye_rotation_deg: Annotated[float, Field(ge=0, le=180, allow_inf_nan=False)] = 0.0


class CalibrateConfig(CalibrationErrorConfig):
    """Camera and hand-eye calibration in the simulator, then the injected errors of the experiment."""

    #: ``estimate``: cv2.calibrateCamera + cv2.calibrateHandEye on rendered pattern views;
    #: ``ground_truth``: skip estimation, start from the true intrinsics and eMc (errors are still injected).
    source: Literal["estimate", "ground_truth"] = "estimate"

    @field_validator("source", mode="before")
    @classmethod
    def _renamed_source(cls, value: object) -> object:
        return _refuse_renamed("calibrate.source", value, {"true": "ground_truth"}, ("estimate", "ground_truth"))

    #: Rendered views of the calibration pattern.
    n_poses: Annotated[int, Field(ge=15)] = 15
    #: Calibration pattern.
    pattern: Literal["chessboard"] = "chessboard"
    #: Inner corners per row of the chessboard.
    pattern_cols: Annotated[int, Field(ge=3)] = 7
    #: Inner corners per column of the chessboard.
    pattern_rows: Annotated[int, Field(ge=3)] = 5
    #: Side of a chessboard square (m).
    square_m: Positive = 0.03


class PlannerConfig(_Model):
    """The path generator (Eq. 1-3, sec. 2 / sec. 3); defaults from :class:`vsplan.planning.PlannerOptions`."""

    #: Influence distance of the barrier (Eq. 3, px), from its limits: the image edges, moved inwards by the disks'
    #: image radius where the planner knows it (the rendered sweeps); else (the paper cases, point features) it acts
    #: on the centres and should exceed the marks' image radius (~20 px at 640x480) plus the tracking error. Each
    #: point's distance to each edge is limited by ``goal_fraction`` of its desired distance, so the goal is never
    #: inside the barrier. Default: 50 px per 640 px of width.
    alpha_px: Positive | None = None
    #: ``"smooth"``: the C2 variant of Eq. (3); ``"paper"``: Eq. (3) as printed (the path chatters at the edge of C).
    barrier: Literal["smooth", "paper"] = _PLANNER.barrier
    #: Each point's influence distance to an edge is at most this fraction of its desired distance to it.
    goal_fraction: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] = _PLANNER.goal_fraction
    #: Use the field-of-view barrier (false: the paper's Fig. 4c, a straight line in Upsilon).
    repulsion: bool = _PLANNER.repulsion
    #: Gain of the attractive force, Eq. (2).
    attractive_gain: Positive = _PLANNER.a
    #: Weight of the repulsive force, Eq. (3).
    repulsive_gain: NonNegative = _PLANNER.b
    #: Step policy of Eq. (1): image displacement (px) of the fastest planned point per step.
    step_px: Positive = _PLANNER.step_px
    #: Iteration cap; default (none given): derived from the problem (:func:`vsplan.planning.core.iteration_budget`).
    max_iterations: Annotated[int, Field(ge=1)] | None = _PLANNER.max_iterations
    #: Local-minimum detector window (steps).
    stall_window: Annotated[int, Field(ge=2)] = _PLANNER.stall_window
    #: Which planner makes the plan (vsplan.planning.strategy): "field" (the paper's potential field alone),
    #: "global" (a sampling-based search in the camera's pose space checked densely against the field's
    #: constraints, vsplan.planning.global_search, its path refined by the field) or "auto" (the field; the
    #: search when the field stalls or runs out of its derived budget: local_minimum, occluded, joint_limit,
    #: iteration_cap without max_iterations). The search finding no path within
    #: global_max_nodes ends the plan no_path_found.
    strategy: Literal["field", "global", "auto"] = "auto"
    #: Budget of the global planner: samples (and at most as many tree nodes) before no_path_found.
    global_max_nodes: Annotated[int, Field(ge=1)] = _SEARCH.max_nodes
    #: Dense edge check of the global planner: largest image motion (px) of a mark or an occluder vertex between
    #: two checked poses.
    global_check_px: Positive = _SEARCH.check_px
    #: Add the occlusion potential of the scene's occluders (vsplan.planning.occlusion) to Eq. (1).
    occlusion_avoidance: bool = True
    #: Clearance of the occlusion potential (px): its barrier is singular when a mark centre is this close to
    #: an occluder's silhouette (the marks' image radius). Default: 24 px per 640 px of width.
    occlusion_clearance_px: NonNegative | None = None
    #: Influence distance of the occlusion potential beyond the clearance (px; absorbs the tracking error).
    #: Default: 40 px per 640 px of width.
    occlusion_margin_px: Positive | None = None
    #: Gain b_o of the occlusion potential.
    occlusion_gain: NonNegative = 1.0

    def occlusion_options(self) -> dict[str, float | None]:
        """Margin, clearance and gain keywords of the planners' occlusion potential (None: the planners'
        defaults for the image width, :func:`vsplan.planning.occlusion.default_margin` / ``default_clearance``)."""
        return {
            "occlusion_margin_px": self.occlusion_margin_px, "occlusion_clearance_px": self.occlusion_clearance_px,
            "occlusion_gain": float(self.occlusion_gain),
        }  # fmt: skip

    #: Joint-limit potential in the plan (T-RA 2002; vsplan.planning.joint_limits): its gain b_q (0 = off, the
    #: paper's planner, which knows nothing of the robot). Needs an arm: an experiment's scene.robot, or a
    #: rendered sweep's rendered.robot = "xarm6" / "panda"; the planner then knows the joints at the initial
    #: image, the kinematics and the hand-eye estimate ...
    joint_limit_gain: NonNegative = 0.0
    #: ... and its active zone at each end of a joint's range, as a fraction of the range.
    joint_limit_zone: Annotated[float, Field(gt=0, lt=0.5, allow_inf_nan=False)] = 0.1

    def search_options(self) -> dict[str, Any]:
        """Keywords of the planners' strategy: ``strategy`` and ``search``
        (:class:`vsplan.planning.global_search.SearchOptions`)."""
        return {"strategy": self.strategy,
                "search": SearchOptions(max_nodes=self.global_max_nodes, check_px=self.global_check_px)}  # fmt: skip

    def alpha(self, width: int) -> float:
        """``alpha_px``, or its default for an image ``width`` px wide (:func:`vsplan.planning.core.default_alpha`)."""
        return float(self.alpha_px) if self.alpha_px is not None else default_alpha(width)

    def options(self, width: int) -> dict[str, Any]:
        """Keyword arguments of :class:`vsplan.planning.PlannerOptions` for an image ``width`` px wide."""
        return {
            "alpha": self.alpha(width), "barrier": self.barrier, "goal_fraction": self.goal_fraction,
            "repulsion": self.repulsion, "a": self.attractive_gain, "b": self.repulsive_gain,
            "step_px": self.step_px, "max_iterations": self.max_iterations, "stall_window": self.stall_window,
        }  # fmt: skip


class PlanConfig(PlannerConfig):
    """The experiment's planner: which one (sec. 2 / sec. 3), or ``method = "none"`` for the classical baselines."""

    #: "known_target" (sec. 2), "planar_target" (sec. 3) or "none" (a classical baseline, no plan).
    method: Literal["known_target", "planar_target", "none"] = "known_target"


#: Closed-loop methods of an experiment's ``servo.method`` ("tracking" follows the plan of ``plan.method``).
ServoMethod = Literal["tracking", "ibvs_current", "ibvs_desired", "ibvs_mean", "pbvs", "vs25d"]


#: Time budget of a run without a tracking reference when ``servo.max_time_s`` is not given (s).
REGULATOR_TIME_S = 60.0


class ServoConfig(_Model):
    r"""The closed loop (sec. 4) and the regulators: timing, gains, measurement, termination.

    Each default is chosen so that the planned method converges on the paper's case on the gantry, with exact
    parameters and with +20 % error on ``fx, fy, u0, v0`` and ``d*`` (``tests/test_servo_sim_paper.py``);
    the figures they give are in ``figures/summary.md`` (``make reproduce-figures``) and the measured
    hazards behind them in ``docs/DESIGN.md``.

    * **Reference timing** -- the time law of :mod:`vsplan.control.timing`: the plan is smoothed along its
      step index and timed from rest to rest with the fastest planned point within ``max_speed_px_s`` and
      ``max_accel_px_s2`` and the planned camera within ``max_speed_m_s``, ``max_speed_deg_s``,
      ``max_accel_m_s2`` and ``max_accel_deg_s2``, inside the gantry's joint rates.
      Why: timed at constant speed along the barrier's zig-zag the reference would move slower than
      intended. ``plan_dt_s = 1 / rate_hz`` is the paper's one raw plan sample per period instead.
    * **Time budget** -- ``max_time_s`` unset: the tracking reference's duration plus ``settle_s``, so a
      converged plan never times out for lack of time (the regulators: ``REGULATOR_TIME_S``).
    * **Feed-forward** -- ``"forward"``: ``L-hat^+ (s*_{k+1} - s*_k) / dt``, the reference's motion over
      the period the twist is applied; the paper's backward difference lags one period
      (``tests/test_control_tracking.py``).
    * **Tracking gains** -- ``tracking_gain`` ``lam`` and ``integral_gain`` = ``lam^2 / 2`` (damping ratio
      1/sqrt(2) of the nominal loop). With a calibration error the feed-forward is wrong in proportion to
      it; the proportional term alone leaves a lag ~ ``Delta v / lam``, the integral absorbs it
      (:class:`~vsplan.control.TrajectoryTrackingIBVS`), and carried along with the feed-forward
      (``integral_follows_feedforward``) it also follows where the feed-forward changes.
    * **Final gain** -- ``final_gain``, small (sec. 5, "a small gain"), on the constant final reference
      brings the error left at the end of the path under ``convergence_px``.
    * **Regulator gain** -- ``gain`` for IBVS, PBVS, 2.5D: twice it saturates the gantry's wrist on the
      paper's case and PBVS's first frame would move a mark beyond the tracker's gate, i.e. the tracker, not
      the method, would fail.
    * **Convergence** -- ``convergence_px`` and the true camera within ``convergence_translation_mm`` /
      ``convergence_rotation_deg`` of the goal: at 640x480 the pixel criterion decides; at 320x240 a residual
      of ``convergence_px`` still allows millimetres along the weakly observable ``t_x`` / ``w_y``
      combination and the regulators keep going until the pose criterion holds too. With pixel noise the
      desired image is taught as the mean of ``teach_frames`` frames and both criteria are judged on means
      over ``convergence_window_frames``, the pose against the one the taught image implies
      (:class:`vsplan.servo.loop.ServoSettings`; docs/DESIGN.md, "Convergence under noise").
    """

    #: Gain lambda of the regulators (IBVS, PBVS, 2.5D), 1/s.
    gain: Positive = REGULATOR_GAIN
    #: Gain lambda of the trajectory tracking (Eq. 15), 1/s.
    tracking_gain: Positive = TRACKING_GAIN
    #: Integral gain lambda_I of the tracking law (1/s^2); default tracking_gain^2 / 2; 0: the paper's law.
    integral_gain: NonNegative | None = None
    #: The integral carried along with the feed-forward, xi_{k+1} = rho_k (xi_k + dt e_k) with
    #: rho_k = f_k . f_{k+1} / ||f_k||^2 where ||f_k|| >= 0.25 of its peak, else only shrinking (0 <= rho <= 1),
    #: and rho_k > 1 only while the integral term is at most half the feed-forward
    #: (vsplan.control.trajectory_tracking.integral_carry: the feed-forward's error is linear in it; the Fig. 7 tracking
    #: error it gives is in docs/DESIGN.md); false: the plain integral (rho = 1). Default (unset): true with the
    #: time law, false with plan_dt_s (the raw plan's feed-forward keeps the barrier's zig-zag).
    integral_follows_feedforward: bool | None = None
    #: Gain on the constant final reference after the planned path ends (the paper's "small gain"), 1/s.
    final_gain: Positive = FINAL_GAIN
    #: Feed-forward of the tracking law: "backward" is the paper's (s*_k - s*_{k-1})/dt, which lags one
    #: period; "forward" (s*_{k+1} - s*_k)/dt is the motion over the period the twist is applied.
    feedforward: Literal["forward", "backward", "none"] = "forward"
    #: Control rate (frames per second): one image, one twist per period 1 / rate_hz.
    rate_hz: Positive = 25.0
    #: Kinematic integration sub-steps per period (rendered robot).
    substeps: Annotated[int, Field(ge=1, le=50)] = 4
    #: Simulated-time budget (s): the run ends ``timeout`` after it. Default: the tracking reference's
    #: duration + settle_s; 60 s for the regulators.
    max_time_s: Positive | None = None
    #: Time allowed after the tracking reference has ended, when max_time_s is not given (s).
    settle_s: Positive = 10.0
    #: Reference timing (vsplan.control.timing): the smoothed plan is timed from rest to rest within these
    #: limits. Image speed of the fastest planned point (px/s); default 0.25 image widths/s ...
    max_speed_px_s: Positive | None = None
    #: ... and its acceleration (px/s^2); default 0.5 image widths/s^2.
    max_accel_px_s2: Positive | None = None
    #: Speed of the planned camera (m/s; a planar plan's translation is scaled by d*-hat).
    max_speed_m_s: Positive = 0.25
    #: Angular speed of the planned camera (deg/s).
    max_speed_deg_s: Positive = 43.0
    #: Acceleration of the planned camera (m/s^2).
    max_accel_m_s2: Positive = 0.5
    #: Angular acceleration of the planned camera (deg/s^2).
    max_accel_deg_s2: Positive = 86.0
    #: ... or seconds of reference per raw plan step instead (the paper's one step per period is 1/rate_hz).
    plan_dt_s: Positive | None = None
    #: Partial occlusion: servo on the measured marks (>= 3) while some are hidden, for at most this long (s);
    #: 0 (default): any unmeasured mark ends the run feature_lost (tracking only; the regulators need every mark).
    max_occlusion_s: NonNegative = 0.0
    #: Online replanning (tracking): plan again from the current image when the tracking error exceeds this
    #: (px), or the reference is infeasible; unset: never replan.
    replan_px: Positive | None = None
    #: Depths in the feedback of the tracking law's L-hat: "observer" (default) estimated online. Planar
    #: plans: the target plane's depths observed from the image motion (vsplan.control.depth_observer; a wrong
    #: K_hat biases the planar plan's normal and with it the depth ratios until L-hat^+ L loses positivity);
    #: known-target plans on a planar model: the marks' depths measured in each image from the model-to-image
    #: homography (vsplan.control.model_depths; ratios independent of K_hat); "plan" the plan's depths
    #: Z*_k / rho_k d*-hat (the paper's L(s*_k, Z*_k)).
    tracking_depth: Literal["observer", "plan"] = "observer"
    #: Depths in L(s, Z) of IBVS with the current / mean interaction matrix: "estimated" (the desired depths
    #: Z*-hat, point IBVS without a depth measurement) or "true_depth" (the simulator's, a perfect depth sensor).
    ibvs_depth: Literal["estimated", "true_depth"] = "estimated"

    @field_validator("ibvs_depth", mode="before")
    @classmethod
    def _renamed_ibvs_depth(cls, value: object) -> object:
        return _refuse_renamed(
            "servo.ibvs_depth", value, {"desired": "estimated", "true": "true_depth"}, ("estimated", "true_depth")
        )

    #: Convergence: every feature within this of the goal image (px) ...
    convergence_px: Positive = 0.5
    #: ... and the true camera within this of the goal position (mm) ...
    convergence_translation_mm: Positive = 2.0
    #: ... and orientation (deg).
    convergence_rotation_deg: Positive = 0.2
    #: Convergence under noise (servo.loop.ServoSettings): the feature error s - s* and the camera's pose error
    #: averaged over this many frames (25 = 1 s at 25 Hz: the mean's noise is 1/5 of a frame's), the image
    #: threshold max(convergence_px, 3 sigma sqrt(1/window + 1/teach_frames)); noise-free: one frame.
    convergence_window_frames: Annotated[int, Field(ge=1, le=1000)] = 25
    #: Teach by showing: the desired image is the mean of this many frames measured at the goal (25 = 1 s at
    #: 25 Hz: its noise is 1/5 of one frame's, sigma / sqrt(25)); identical frames (no noise) are measured once.
    teach_frames: Annotated[int, Field(ge=1, le=1000)] = 25
    #: The initial image the planners are given is the mean of this many frames measured at rest at the
    #: initial pose before the run starts (vsplan.teach.measure_at_rest; one noisy frame of a small oblique
    #: target can put its pose behind the camera); identical frames (no noise) are measured once.
    initial_frames: Annotated[int, Field(ge=1, le=1000)] = 25
    #: Divergence: camera-target distance beyond this (m).
    max_distance_m: Positive = 5.0
    #: Damping of the damped-least-squares inverse of the robot Jacobian.
    dls_damping: NonNegative = 1e-3
    #: Tracking gate (px per frame); default 15 px at 320 px width, scaled with the image width.
    gate_px: Positive | None = None

    @model_validator(mode="after")
    def _one_timing(self) -> ServoConfig:
        if self.max_speed_px_s is not None and self.plan_dt_s is not None:
            raise ValueError("give servo.max_speed_px_s or servo.plan_dt_s, not both")
        if self.max_accel_px_s2 is not None and self.plan_dt_s is not None:
            raise ValueError("give servo.max_accel_px_s2 (the time law) or servo.plan_dt_s, not both")
        return self

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.rate_hz

    def gate(self, width: int) -> float:
        """Tracking gate (px) for an image ``width`` px wide."""
        return float(self.gate_px) if self.gate_px is not None else 15.0 * width / 320.0

    def reference_timing(self, width: int) -> dict[str, Any]:
        """``{"plan_dt": s}`` or ``{"limits": PathLimits}`` for :class:`~vsplan.control.TrajectoryTrackingIBVS`.

        The limits' defaults scale with the image width (160 px/s and 320 px/s^2 at 640 px, half at 320 px:
        the same camera motion); the camera limits are converted to rad.
        """
        from vsplan.control.timing import PathLimits

        if self.plan_dt_s is not None:
            return {"plan_dt": float(self.plan_dt_s)}
        v = self.max_speed_px_s if self.max_speed_px_s is not None else 0.25 * width
        a = self.max_accel_px_s2 if self.max_accel_px_s2 is not None else 0.5 * width
        return {"limits": PathLimits(
            float(v), float(a), max_speed_m_s=self.max_speed_m_s, max_accel_m_s2=self.max_accel_m_s2,
            max_speed_rad_s=math.radians(self.max_speed_deg_s), max_accel_rad_s2=math.radians(self.max_accel_deg_s2),
        )}  # fmt: skip

    @property
    def integral(self) -> float:
        """The tracking law's integral gain ``lambda_I`` (1/s^2): ``integral_gain`` or ``tracking_gain^2 / 2``."""
        if self.integral_gain is not None:
            return float(self.integral_gain)
        return default_integral_gain(self.tracking_gain)


class ExperimentServoConfig(ServoConfig):
    """The experiment's closed loop: :class:`ServoConfig` and the one method it runs."""

    #: "tracking" (the paper's, on the plan of plan.method) or a classical regulator (plan.method = "none").
    method: ServoMethod = "tracking"

    @model_validator(mode="after")
    def _gain_of_the_method(self) -> ExperimentServoConfig:
        if self.method == "tracking" and self.gain != ServoConfig.model_fields["gain"].default:
            raise ValueError("servo.gain is the regulators' gain; the tracking law's is servo.tracking_gain")
        return self


class FaultsConfig(_Model):
    """Fault injection in the servo loop (all off by default); see :mod:`vsplan.servo.faults`.

    The faults change what the controller is given, never the motion or the ground truth the convergence
    rule checks, so a faulty run converges or ends with a named outcome.
    """

    #: Gaussian noise on every measured centroid coordinate (px, standard deviation).
    pixel_noise_px: Annotated[float, Field(ge=0, le=50, allow_inf_nan=False)] = 0.0
    #: Probability that a frame's measurement is not delivered: the controller reuses the previous one.
    drop_fraction: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = 0.0
    #: The controller is given the measurement of ``latency_frames`` frames ago.
    latency_frames: Annotated[int, Field(ge=0, le=10)] = 0
    #: Mark(s) (model order) hidden by a dark disk in the scene during ``occlude_frames`` frames from
    #: ``occlude_start_frame``; -1 = none. The tracking law servos on the others while they suffice
    #: (servo.max_occlusion_s) and re-acquires the hidden ones.
    occlude_mark: Annotated[int, Field(ge=-1)] | list[Annotated[int, Field(ge=0)]] = -1
    #: First occluded frame.
    occlude_start_frame: Annotated[int, Field(ge=0)] = 0
    #: Number of occluded frames.
    occlude_frames: Annotated[int, Field(ge=0)] = 0
    #: Push: from this time (s) the camera screw push_twist is added to the command for push_duration_s.
    push_time_s: NonNegative | None = None
    #: Duration of the push (s).
    push_duration_s: Positive = 0.2
    #: The push's camera screw: (vx, vy, vz) m/s, (wx, wy, wz) deg/s, camera frame.
    push_twist: tuple[Finite, Finite, Finite, Finite, Finite, Finite] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    #: Target move: at this time (s) the target plate moves by (target_move_t_mm, target_move_rotvec_deg).
    target_move_time_s: NonNegative | None = None
    #: Translation of the move, in the target's frame (mm).
    target_move_t_mm: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    #: Rotation of the move (rotation vector, deg), in the target's frame.
    target_move_rotvec_deg: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    #: The move is made at a constant screw over this long (s): the plate slides, the tracker follows it.
    target_move_duration_s: Positive = 0.5

    @property
    def occluded_marks(self) -> tuple[int, ...]:
        """The occluded marks (model order), empty for none."""
        marks = [self.occlude_mark] if isinstance(self.occlude_mark, int) else list(self.occlude_mark)
        return tuple(sorted({int(j) for j in marks if int(j) >= 0}))

    @model_validator(mode="after")
    def _occlusion_window(self) -> FaultsConfig:
        if self.occluded_marks and self.occlude_frames == 0:
            raise ValueError("occlude_mark is set but occlude_frames = 0: give the number of occluded frames")
        return self


class LoggingConfig(_Model):
    """What the servo stage writes besides its state."""

    #: Write /servo/camera/image every ``image_every`` frames (JPEG); 0 = never.
    image_every: Annotated[int, Field(ge=0)] = 1
    #: JPEG quality of the logged images.
    jpeg_quality: Annotated[int, Field(ge=10, le=100)] = 80
    #: Close an MCAP chunk at least this often (s of simulated time): a killed run keeps its log.
    flush_interval_s: Positive = 1.0


class ExperimentConfig(_Model):
    """A whole experiment: one TOML file for calibrate -> plan -> servo -> analyze."""

    #: Name of the experiment (in the logs and reports).
    name: str = "experiment"
    #: The one seed: numpy SeedSequence spawned per stage.
    seed: Annotated[int, Field(ge=0)] = 0
    camera: CameraConfig = CameraConfig()
    scene: SceneConfig = SceneConfig()
    target: TargetConfig = TargetConfig()
    sim: SimConfig = SimConfig()
    calibrate: CalibrateConfig = CalibrateConfig()
    plan: PlanConfig = PlanConfig()
    servo: ExperimentServoConfig = ExperimentServoConfig()
    faults: FaultsConfig = FaultsConfig()
    sensor: SensorConfig = SensorConfig()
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
        if self.target.kind == "aruco" and self.scene.marks_m is not None:
            raise ValueError(
                "scene.marks_m: a target.kind = 'aruco' target's features are its marker's four "
                "corners (side scene.target_side_m); remove marks_m"
            )
        if self.target.kind == "aruco" and self.faults.occluded_marks:
            raise ValueError("faults.occlude_mark hides a disk; a target.kind = 'aruco' marker has none")
        if any(j >= n_marks for j in self.faults.occluded_marks):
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
