"""Time-stamped measurements (``Observation.frame``): the tracking law moves a stale or late measurement forward
by the image motion its model predicts for the twists applied since it was taken
(:meth:`vsplan.control.trajectory_tracking.TrajectoryTrackingIBVS.twist`, ``measured_at``).

Paper case (known target, exact calibration), projection mode, the registry's planned_known controller with
the config's defaults, faults injected by :class:`~vsplan.servo.faults.FaultyPlant` (seed 0). "Unstamped" is
the same faulty plant with the stamps removed: the law then compares a stale measurement with the moving
reference (the behaviour before stamps).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vsplan import methods
from vsplan.camera import interaction_matrix
from vsplan.cases import paper_case
from vsplan.config import PlannerConfig, ServoConfig
from vsplan.errors import InvalidInputError
from vsplan.servo.faults import FaultSettings, FaultyPlant
from vsplan.servo.loop import Outcome, ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant

CASE = paper_case()
KNOWLEDGE = methods.Knowledge(CASE.intrinsics.K, CASE.d_star, CASE.model_points, CASE.intrinsics.image_size)


def _plan(method: str = "planned_known"):
    return methods.plan(method, KNOWLEDGE, CASE.s_init, CASE.s_goal, PlannerConfig())


@pytest.fixture(scope="module")
def plan():
    return _plan()


def _controller(plan, method: str = "planned_known"):
    inputs = methods.ControllerInputs(KNOWLEDGE, CASE.s_goal, plan, ServoConfig())
    return methods.make_controller(method, inputs)[0]


class _Unstamped:
    """The wrapped plant with every observation's stamp removed."""

    def __init__(self, plant) -> None:
        self._plant = plant

    def __getattr__(self, name):
        return getattr(self._plant, name)

    def observe(self):
        return dataclasses.replace(self._plant.observe(), frame=None)


def _run(plan, faults: FaultSettings, stamped: bool, method: str = "planned_known"):
    faulty = FaultyPlant(ProjectionPlant.from_case(CASE, dt=0.04), faults, rng=np.random.default_rng(0))
    plant = faulty if stamped else _Unstamped(faulty)
    ctl = _controller(plan, method)
    r = run_servo(plant, ctl, ServoSettings.from_config(ServoConfig(), CASE.s_goal, np.eye(4)))
    return r, faulty.log


def _true_tracking_error(r, log, latency: int) -> float:
    """Max over the frames whose measurement is fresh (not a dropped frame) of the measurement against the
    reference of the frame it was measured at (px), from an unstamped run's record (whose ``s_star`` is the
    reference of the frame the measurement is delivered at)."""
    s, s_star = r.record["s"], r.record["s_star"]
    dropped = set(log.dropped)
    errs = [np.linalg.norm(s[k] - s_star[k - latency], axis=1).max()
            for k in range(latency, len(s)) if k not in dropped and np.isfinite(s_star[k - latency]).all()]  # fmt: skip
    return float(max(errs))


@pytest.mark.parametrize(
    ("method", "faults", "unstamped_outcome"),
    [("planned_known", FaultSettings(drop_fraction=0.3), Outcome.CONVERGED),
     ("planned_known", FaultSettings(latency_frames=3), Outcome.FEATURE_LOST),
     ("planned_planar", FaultSettings(drop_fraction=0.3), Outcome.CONVERGED)],
    ids=["known-drop30", "known-latency3", "planar-drop30"],
)  # fmt: skip
def test_stamped_measurements_keep_the_tracking_error_at_the_clean_runs(method, faults, unstamped_outcome):
    # measured: stamped 0.18 / 0.40 / 0.25 px, the clean run 0.1-0.3 px; unstamped 14.6 px (known drop30,
    # converged), 73 px and lost at frame 30 (latency3), 15.4 px (planar drop30, converged 14 frames later).
    # Bounds: 1 px (the loop's own accuracy is 0.5 px at the goal) against 10 px.
    # The stamped run's record compares each measurement with the reference of its own frame, so its metric is that
    # error (every frame, the stale ones too).
    plan = _plan(method)
    r, log = _run(plan, faults, stamped=True, method=method)
    assert r.outcome is Outcome.CONVERGED, r.message
    assert r.metrics.final_translation_error_mm <= 2.0
    assert r.metrics.max_tracking_error_px <= 1.0
    u, ulog = _run(plan, faults, stamped=False, method=method)
    assert u.outcome is unstamped_outcome, u.message
    assert _true_tracking_error(u, ulog, faults.latency_frames) >= 10.0


def test_a_fresh_stamp_changes_nothing_and_a_future_stamp_is_refused(plan):
    """``measured_at = k`` is the unstamped law bit for bit (no prediction); ``measured_at > k`` is an error."""
    a, b = _controller(plan), _controller(plan)
    a.reset()
    b.reset()
    rng = np.random.default_rng(3)
    for k in range(20):
        s = plan.features[min(k, plan.steps - 1)] + rng.normal(0.0, 0.5, CASE.s_goal.shape)
        Ta, ia = a.twist(s, k)
        Tb, ib = b.twist(s, k, measured_at=k)
        np.testing.assert_array_equal(Ta, Tb)
        assert "s_predicted" not in ib
    with pytest.raises(InvalidInputError, match="measured_at"):
        b.twist(s, 20, measured_at=21)


def test_a_stale_measurement_is_moved_by_the_models_image_motion(plan):
    """Frame k given the measurement of frame k - 2: the law evaluates Eq. (14) on
    x_m + dt (L-hat_{k-2} T_{k-2} + L-hat_{k-1} T_{k-1}), reported as ``s_predicted`` (px)."""
    ctl = _controller(plan)
    ctl.reset()
    s0 = plan.features[0] + 0.3
    ctl.twist(s0, 0, measured_at=0)
    T1, _ = ctl.twist(plan.features[1], 1, measured_at=1)
    T2, _ = ctl.twist(plan.features[1], 2, measured_at=1)  # frame 2 dropped: frame 1's measurement again
    _, info = ctl.twist(plan.features[1], 3, measured_at=1)
    K = CASE.intrinsics.K
    x1 = (plan.features[1] - K[:2, 2]) / [K[0, 0], K[1, 1]]
    # L-hat_j as the law used it: a known-target plan's depths measured in the image given (frames 1 and 2:
    # frame 1's), vsplan.control.model_depths
    L1, L2 = (interaction_matrix(ctl.x_ref[j], ctl.model_depths.depths(plan.features[1])) for j in (1, 2))
    dx = ctl.dt * (L1 @ T1 + L2 @ T2)
    expected = (x1.ravel() + dx).reshape(-1, 2) * [K[0, 0], K[1, 1]] + K[:2, 2]
    np.testing.assert_allclose(info["s_predicted"], expected, rtol=0, atol=1e-9)


def test_a_stale_measurement_is_recorded_against_its_own_frames_reference(plan):
    """The loop's ``s_star`` (and so ``tracking_error_px``) of a frame that re-delivers frame m's measurement is the
    reference of frame m (``info["s_star_measured"]``), not of the frame it is delivered at."""
    faulty = FaultyPlant(ProjectionPlant.from_case(CASE, dt=0.04), FaultSettings(drop_fraction=0.3),
                         rng=np.random.default_rng(0))  # fmt: skip
    ctl = _controller(plan)
    r = run_servo(faulty, ctl, ServoSettings.from_config(ServoConfig(), CASE.s_goal, np.eye(4)))
    dropped = [k for k in faulty.log.dropped if 0 < k < ctl.K_end]
    assert len(dropped) > 10
    for k in dropped:
        m = max(j for j in range(k) if j not in set(faulty.log.dropped))  # the frame last delivered fresh
        np.testing.assert_array_equal(r.record["s_star"][k], ctl.s_ref[m])
        np.testing.assert_array_equal(r.info[k]["s_star"], ctl.s_ref[k])


@pytest.mark.slow
def test_the_gantrys_30pct_dropped_frames_track_within_20px(tmp_path):
    """experiments/fault_table.py's 30 % dropped-frame row (configs/paper/fig5_known_target.toml on the gantry,
    rendered): converged with a maximum tracking error of 1.83 px measured (the clean run 0.26 px). Compared
    with the reference of the frame it is delivered at (the record before ``s_star_measured``) the same run
    counts the staleness: 44.8 px. Asserted: the issue's 20 px."""
    from vsplan.config import load_config
    from vsplan.stages.calibrate import run_calibrate
    from vsplan.stages.plan import run_plan
    from vsplan.stages.servo import run_servo_stage

    path = "configs/paper/fig5_known_target.toml"
    cfg = load_config(path, {"faults.drop_fraction": 0.3})
    run_calibrate(cfg, tmp_path)
    run_plan(cfg, tmp_path)
    r = run_servo_stage(cfg, tmp_path)
    assert r.outcome is Outcome.CONVERGED, r.message
    assert r.metrics.max_tracking_error_px < 20.0
