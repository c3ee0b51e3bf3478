"""One default per setting: the library, `vsplan run` (experiment TOML) and `vsplan sweep` (sweep TOML) agree.

The planner's defaults live in :class:`vsplan.planning.PlannerOptions`, the closed loop's in
:class:`vsplan.config.ServoConfig`; the experiment and sweep configs use those same section models, and the
library functions read their defaults from them. Each assertion below compares values that used to be
written in two or three places (and disagreed: step 0.002 vs 0.01, 60 vs 30 s, 2 vs 1 mm, 0.2 vs 0.1 deg).
"""

from __future__ import annotations

import inspect
import math
from dataclasses import fields

import numpy as np
import pytest

from vsplan.cases import paper_case
from vsplan.config import (
    REGULATOR_TIME_S,
    CalibrationErrorConfig,
    CameraConfig,
    ExperimentConfig,
    FaultsConfig,
    PlannerConfig,
    ServoConfig,
    config_from_dict,
)
from vsplan.control import PBVS, ClassicalIBVS, Servo25D, TrajectoryTrackingIBVS
from vsplan.planning import PlannerOptions
from vsplan.planning.core import default_alpha
from vsplan.servo.loop import ServoSettings
from vsplan.sim.scene import build_paper_scene
from vsplan.sweep.sweep_config import SweepConfig, sweep_config_from_dict

SHARED_PLANNER_KEYS = {"alpha_px", "barrier", "goal_fraction", "repulsion", "attractive_gain", "repulsive_gain",
                       "step_px", "max_iterations", "stall_window", "occlusion_avoidance", "occlusion_clearance_px",
                       "occlusion_margin_px", "occlusion_gain"}  # fmt: skip


def test_experiment_and_sweep_share_the_section_models():
    exp, sw = ExperimentConfig.model_fields, SweepConfig.model_fields
    assert exp["camera"].annotation is sw["camera"].annotation is CameraConfig
    assert issubclass(exp["servo"].annotation, sw["servo"].annotation) and sw["servo"].annotation is ServoConfig
    assert issubclass(exp["plan"].annotation, sw["plan"].annotation) and sw["plan"].annotation is PlannerConfig
    # the experiment's sections add only the one method an experiment runs
    assert set(exp["servo"].annotation.model_fields) - set(ServoConfig.model_fields) == {"method"}
    # ... the same for the plan (the joint-limit potential is a planner key of both: an arm sweep plans with it)
    assert set(exp["plan"].annotation.model_fields) - set(PlannerConfig.model_fields) == {"method"}
    assert SHARED_PLANNER_KEYS <= set(PlannerConfig.model_fields)  # (+ the occlusion potential's keys)
    # calibration errors and faults: the same keys (the sweep's may be distributions), same defaults
    sweep_cal = sw["calibrate"].annotation.model_fields
    for key in CalibrationErrorConfig.model_fields:
        assert key in exp["calibrate"].annotation.model_fields and key in sweep_cal
        assert sweep_cal[key].default == CalibrationErrorConfig.model_fields[key].default
    assert issubclass(sw["faults"].annotation, FaultsConfig)  # the same keys; pixel_noise_px drawn per trial
    assert set(sw["faults"].annotation.model_fields) == set(FaultsConfig.model_fields)


def test_the_same_defaults_through_run_and_sweep():
    exp = config_from_dict({})
    sw = sweep_config_from_dict({})
    for name in ServoConfig.model_fields:
        assert getattr(exp.servo, name) == getattr(sw.servo, name), name
    for name in PlannerConfig.model_fields:
        assert getattr(exp.plan, name) == getattr(sw.plan, name), name
    assert exp.camera == sw.camera
    assert exp.plan.options(640) == sw.plan.options(640)
    assert sw.calibrate.intrinsics_error.value == exp.calibrate.intrinsics_error
    assert sw.calibrate.d_star_error.value == exp.calibrate.d_star_error
    assert sw.faults.pixel_noise_px.value == exp.faults.pixel_noise_px
    for name in FaultsConfig.model_fields:
        if name != "pixel_noise_px":
            assert getattr(sw.faults, name) == getattr(exp.faults, name), name


def test_planner_defaults_come_from_the_library():
    opts = PlannerOptions()
    cfg = PlannerConfig()
    assert (cfg.step_px, cfg.max_iterations, cfg.stall_window, cfg.repulsion) == (
        opts.step_px, opts.max_iterations, opts.stall_window, opts.repulsion)  # fmt: skip
    assert (cfg.barrier, cfg.goal_fraction) == (opts.barrier, opts.goal_fraction) == ("smooth", 0.5)
    assert (cfg.attractive_gain, cfg.repulsive_gain) == (opts.a, opts.b)
    # alpha: the library resolves the same per-width default as the configs (50 px per 640 px)
    for width in (160, 320, 640, 1280):
        assert opts.for_image(width).alpha == cfg.alpha(width) == default_alpha(width) == 50.0 * width / 640
    # every PlannerOptions field the configs expose is one of theirs
    exposed = {"alpha", "barrier", "goal_fraction", "repulsion", "a", "b", "step_px", "max_iterations", "stall_window"}
    assert exposed <= {f.name for f in fields(PlannerOptions)}
    assert set(cfg.options(640)) == exposed


def test_the_servo_loop_defaults_are_the_configs():
    sv = ServoConfig()
    st = ServoSettings(np.zeros((4, 2)), np.eye(4))
    # no budget given: the regulators' 60 s, and for a tracking reference its duration + settle_s (the loop)
    assert sv.max_time_s is None and st.max_time_s == REGULATOR_TIME_S == 60.0
    assert st.settle_s is None and ServoSettings.from_config(sv, np.zeros((4, 2)), np.eye(4)).settle_s == sv.settle_s
    assert st.tol_px == sv.convergence_px
    assert st.tol_translation_m == sv.convergence_translation_mm / 1000.0 == 2e-3
    assert st.tol_rotation_rad == math.radians(sv.convergence_rotation_deg)
    assert st.max_distance_m == sv.max_distance_m
    built = ServoSettings.from_config(sv, np.zeros((4, 2)), np.eye(4))
    for f in ("max_time_s", "tol_px", "tol_translation_m", "tol_rotation_rad", "max_distance_m"):
        assert getattr(built, f) == getattr(st, f), f


def test_the_regulators_default_gain_is_the_configs():
    """ClassicalIBVS, PBVS and Servo25D built without ``lam`` use ``servo.gain``'s default (0.5/s), the one
    value (vsplan.control.base.REGULATOR_GAIN); they used to default to 1/s."""
    gain = ServoConfig.model_fields["gain"].default
    assert gain == ServoConfig().gain == 0.5
    for cls in (ClassicalIBVS, PBVS, Servo25D):
        assert inspect.signature(cls).parameters["lam"].default == gain, cls.__name__
    case = paper_case()
    K, s_goal = case.intrinsics.K, case.s_goal
    built = (ClassicalIBVS(s_goal, np.full(4, case.d_star), K), PBVS(case.model_points, s_goal, K),
             Servo25D(s_goal, K, d_star_hat=case.d_star))  # fmt: skip
    for ctl in built:
        assert ctl.lam == gain, type(ctl).__name__
        T, info = ctl.twist(case.s_init, 0)
        assert info["lambda"] == gain and np.all(np.isfinite(T)), type(ctl).__name__


def test_the_camera_default_is_the_scene_builders():
    """``build_paper_scene`` without ``fx``/``u0`` builds the camera ``[camera]`` defaults to, at two sizes."""
    sig = inspect.signature(build_paper_scene)
    assert all(sig.parameters[k].default is None for k in ("fx", "fy", "u0", "v0"))
    for width, height in ((640, 480), (320, 240)):
        cam = CameraConfig(width=width, height=height).intrinsics()
        with build_paper_scene(width, height, robot="gantry") as scene:
            built = scene.intrinsics
        assert (built.fx, built.fy, built.u0, built.v0, built.width, built.height) == (
            cam.fx, cam.fy, cam.u0, cam.v0, cam.width, cam.height)  # fmt: skip
        # the paper case's field of view: 800 px per 640 px of width, principal point at the centre
        assert (cam.fx, cam.fy, cam.u0, cam.v0) == (800.0 * width / 640, 800.0 * width / 640, width / 2, height / 2)


def test_the_experiment_injects_the_sweeps_calibration_errors(tmp_path):
    """The hand-eye error and the independent intrinsics model of a sweep's [calibrate] work in an experiment."""
    from vsplan.geometry import pose_error
    from vsplan.stages.calibrate import load_calibration, run_calibrate

    cfg = config_from_dict({"camera": {"width": 320, "height": 240}, "calibrate": {
        "source": "ground_truth", "intrinsics_error": 0.1, "intrinsics_model": "independent",
        "hand_eye_translation_mm": 3.0, "hand_eye_rotation_deg": 1.5}})  # fmt: skip
    rec = run_calibrate(cfg, tmp_path)
    cal = load_calibration(tmp_path)
    K, K_used = np.asarray(rec["K_true"]).reshape(3, 3), cal.K_used
    ratios = np.array([K_used[0, 0] / K[0, 0], K_used[1, 1] / K[1, 1], K_used[0, 2] / K[0, 2], K_used[1, 2] / K[1, 2]])
    np.testing.assert_allclose(np.abs(ratios - 1.0), 0.1, rtol=1e-12)  # each of fx, fy, u0, v0 by 1 +/- 10 %
    dt, dr = pose_error(np.asarray(rec["eMc_true"]).reshape(4, 4), cal.eMc_used)
    assert dt * 1e3 == pytest.approx(3.0, abs=1e-9) and math.degrees(dr) == pytest.approx(1.5, abs=1e-9)
    assert rec["injected_hand_eye_translation_mm"] == 3.0 and rec["intrinsics_model"] == "independent"


def test_the_tracking_laws_defaults_are_the_configs():
    """TrajectoryTrackingIBVS built without gains uses ``servo.tracking_gain``, ``servo.final_gain`` and
    ``servo.integral``'s defaults (12/s, 1.5/s, 72/s^2: vsplan.control.base); it used to default to 1/s, 0.5/s
    and no integral, so the library and the config tracked differently."""
    cfg = ServoConfig()
    assert (cfg.tracking_gain, cfg.final_gain, cfg.integral) == (12.0, 1.5, 72.0)
    case = paper_case()
    ref = np.repeat(case.s_goal[None], 5, axis=0)
    ctl = TrajectoryTrackingIBVS(ref, np.full((5, 4), case.d_star), case.intrinsics.K, cfg.dt)
    assert (ctl.lam, ctl.lam_final, ctl.integral_gain) == (cfg.tracking_gain, cfg.final_gain, cfg.integral)
    assert TrajectoryTrackingIBVS(ref, np.full((5, 4), case.d_star), case.intrinsics.K, cfg.dt,
                                  lam=4.0).integral_gain == 8.0  # fmt: skip


def test_the_rendered_supersampling_default_is_one_value():
    """The box-filtered marks (``supersample = 2``) are the default of the plant, the pipeline's experiment and
    view capture (``vsplan.sim.rendering.DEFAULT_SUPERSAMPLE``) and of a sweep's ``[rendered] supersample``: the
    sweep config keeps its own literal (loading it must not import PyBullet), so this test holds them equal."""
    from vsplan.experiment import run_experiment
    from vsplan.sim.bullet_plant import BulletPlant
    from vsplan.sim.rendering import DEFAULT_SUPERSAMPLE
    from vsplan.sim.views import capture_views
    from vsplan.sweep.sweep_config import RenderedSpec

    assert DEFAULT_SUPERSAMPLE == 2
    assert RenderedSpec().supersample == DEFAULT_SUPERSAMPLE
    for fn in (BulletPlant.__init__, run_experiment, capture_views):
        assert inspect.signature(fn).parameters["supersample"].default == DEFAULT_SUPERSAMPLE, fn


def test_the_roi_rendering_default_is_one_value():
    """Rendering only the windows around the tracked marks is the default of the plant, the pipeline's
    ``[sim] roi``, the experiment, the plant factory and a sweep's ``[rendered] roi``
    (``vsplan.sim.roi_render.DEFAULT_ROI``); the configs keep their own literal (loading them must not import
    PyBullet), so this test holds them equal."""
    from vsplan.config import SimConfig
    from vsplan.experiment import run_experiment
    from vsplan.sim.bullet_plant import BulletPlant
    from vsplan.sim.roi_render import DEFAULT_ROI
    from vsplan.sim.views import make_plant
    from vsplan.sweep.sweep_config import RenderedSpec

    assert RenderedSpec().roi == SimConfig().roi == DEFAULT_ROI
    for fn in (BulletPlant.__init__, run_experiment, make_plant):
        assert inspect.signature(fn).parameters["roi"].default == DEFAULT_ROI, fn
