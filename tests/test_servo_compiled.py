"""The closed loop's compiled frames (vsplan.servo.compiled) give the readable loop's run bit for bit: the same
record (every column), the same controller infos, outcome, message and metrics, on the paper case with the
measured and the plan's depths, wrong intrinsics, a loss margin that loses marks, a timeout and a divergence; and
they only take over where the run qualifies (a noisy plant, a streamed run take the readable loop)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vsplan import methods
from vsplan.cases import paper_case
from vsplan.config import PlannerConfig, ServoConfig
from vsplan.servo.compiled import compiled_frames
from vsplan.servo.loop import ServoSettings, _ServoLoop, run_servo
from vsplan.servo.projection import ProjectionPlant

CASE = paper_case()


def _inputs(K_scale: float = 1.0, depth: str = "observer", servo: ServoConfig | None = None):
    K_hat = CASE.intrinsics.K.copy()
    K_hat[:2] *= K_scale  # fx, fy, u0, v0 scaled: a wrong calibration
    kn = methods.Knowledge(K_hat, CASE.d_star * K_scale, CASE.model_points, CASE.intrinsics.image_size)
    plan = methods.plan("planned_known", kn, CASE.s_init, CASE.s_goal, PlannerConfig())
    assert plan.converged
    sv = (servo or ServoConfig()).model_copy(update={"tracking_depth": depth})
    return methods.ControllerInputs(kn, CASE.s_goal, plan, sv), sv


def _run(inputs, sv, compiled: bool, plant_kw=None, settings_kw=None):
    ctl = methods.make_controller("planned_known", inputs)[0]
    plant_kw = dict(plant_kw or {})
    wMc0 = CASE.gMi.copy()
    wMc0[:3, 3] += plant_kw.pop("start_offset_m", 0.0)  # the camera off the plan's start: the integral grows
    plant = ProjectionPlant(CASE.model_points, CASE.gMo, CASE.intrinsics, wMc0, dt=sv.dt, **plant_kw)
    settings = ServoSettings.from_config(sv, CASE.s_goal, np.eye(4))
    if settings_kw:
        settings = ServoSettings(**{**settings.__dict__, **settings_kw})
    return run_servo(plant, ctl, settings, compiled=compiled)


def _assert_same_run(a, b) -> None:
    assert (a.outcome, a.message, a.frame, a.metrics, a.events) == (b.outcome, b.message, b.frame, b.metrics, b.events)
    assert a.record.keys() == b.record.keys()
    for key, x in a.record.items():
        y = b.record[key]
        assert x.dtype == y.dtype and x.shape == y.shape, key
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), key
    assert len(a.info) == len(b.info)
    for ia, ib in zip(a.info, b.info, strict=True):
        assert ia.keys() == ib.keys()
        for key, v in ia.items():
            assert np.array_equal(v, ib[key]) if isinstance(v, np.ndarray) else v == ib[key], key


@pytest.mark.parametrize(
    ("K_scale", "depth", "run_kw", "settings_kw", "outcome"),
    [
        (1.0, "observer", None, None, "converged"),  # the measured model depths (the default law)
        (1.0, "plan", None, None, "converged"),  # the paper's law (Eq. 14)
        (1.2, "observer", None, None, None),  # a 20 % wrong calibration: the integral and the carry at work
        # the final phase compiled (the error above 0.05 px there) and the carry's limit (the integral beyond half
        # the feed-forward on 3 frames, the camera started 5 cm off the plan's start)
        (1.0, "plan", {"start_offset_m": np.array([0.05, -0.05, 0.0])}, {"tol_px": 0.05}, "converged"),
        (1.3, "observer", {"integral_gain": 5.0}, {"tol_px": 0.05}, "converged"),  # an integral in the final phase
        (1.0, "plan", {"blob_radius_px": 95.0}, None, "feature_lost"),  # a mark within 95 px of the border
        (1.0, "plan", None, {"max_time_s": 2.0, "settle_s": None}, "timeout"),
        (1.0, "plan", None, {"max_distance_m": 0.74}, "diverged"),  # the camera retreats past 0.74 m
    ],
)
def test_compiled_frames_give_the_readable_loops_run_bit_for_bit(K_scale, depth, run_kw, settings_kw, outcome):
    plant_kw = dict(run_kw or {})  # the plant's keywords, and the law's integral gain
    gain = plant_kw.pop("integral_gain", None)
    inputs, sv = _inputs(K_scale, depth, None if gain is None else ServoConfig(integral_gain=gain))
    readable = _run(inputs, sv, False, plant_kw, settings_kw)
    fast = _run(inputs, sv, True, plant_kw, settings_kw)
    if outcome is not None:
        assert readable.outcome.value == outcome, readable.message
    _assert_same_run(readable, fast)
    # the compiled path ran: a block's frames share one compute time (its share of the call); the readable loop
    # times each frame apart (measured: 1 distinct value per compiled block against ~150 of 152 frames)
    frames = fast.frame + 1
    if frames > 20:
        assert np.unique(fast.compute_time_s).size < frames / 4
        assert np.unique(readable.compute_time_s).size > frames / 2


def test_only_qualifying_runs_are_compiled():
    inputs, sv = _inputs()
    settings = ServoSettings.from_config(sv, CASE.s_goal, np.eye(4))

    def loop(plant, on_frame=None, settings=settings):
        return _ServoLoop(plant, methods.make_controller("planned_known", inputs)[0], settings, on_frame)

    assert compiled_frames(loop(ProjectionPlant.from_case(CASE, dt=sv.dt))) is not None
    noisy = ProjectionPlant.from_case(CASE, dt=sv.dt, noise_px=0.3, rng=np.random.default_rng(0))
    assert compiled_frames(loop(noisy)) is None
    limited = ProjectionPlant.from_case(CASE, dt=sv.dt, position_limits=([-1, -1, -1], [1, 1, 1]))
    assert compiled_frames(loop(limited)) is None
    assert compiled_frames(loop(ProjectionPlant.from_case(CASE, dt=sv.dt), on_frame=lambda *a: None)) is None
    windowed = ServoSettings.from_config(sv, CASE.s_goal, np.eye(4), noise_px=0.3, teach_frames=25)
    assert compiled_frames(loop(ProjectionPlant.from_case(CASE, dt=sv.dt), settings=windowed)) is None
    ctl = methods.make_controller("ibvs_current", inputs)[0]  # a regulator: every frame through the readable loop
    assert compiled_frames(_ServoLoop(ProjectionPlant.from_case(CASE, dt=sv.dt), ctl, settings, None)) is None


def _rows(cfg, trials, monkeypatch, compiled: bool):
    """The sweep's rows of ``trials`` (planned methods), the compiled frames on or off."""
    import vsplan.servo.compiled as compiled_module
    from vsplan.sweep.trial import run_trials

    with monkeypatch.context() as m:
        if not compiled:
            m.setattr(compiled_module, "compiled_frames", lambda loop: None)
        rows = run_trials(cfg, trials)
    return [{k: v for k, v in r.items() if not k.endswith("time_s")} for r in rows]


def test_sweep_rows_are_the_readable_loops(monkeypatch):
    """broad_targets_20pct's first trials (K_hat and d*-hat 20 % off, so the depth observer learns; planned methods:
    the measured model depths, the observer behind the plane-normal check, wrong normals replanned): every row equal
    with the compiled frames on and off (each kernel mutation tried of the observer's state fails it)."""
    from vsplan.sweep.sweep_config import load_sweep_config

    cfg = load_sweep_config(
        "configs/sweeps/broad_targets_20pct.toml", {"trials": 12, "methods": ["planned_known", "planned_planar"]}
    )
    trials = list(range(12))
    fast = _rows(cfg, trials, monkeypatch, True)
    readable = _rows(cfg, trials, monkeypatch, False)
    assert len(fast) == len(readable) == 24
    for a, b in zip(readable, fast, strict=True):
        assert a.keys() == b.keys()
        for key, v in a.items():
            same = (v == b[key]) or (isinstance(v, float) and math.isnan(v) and math.isnan(b[key]))
            assert same, (a["trial"], a["method"], key, v, b[key])
