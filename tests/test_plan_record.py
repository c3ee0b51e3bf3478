"""The plan's record: a PlanResult written to plan.mcap and read back is the same PlanResult, field by field."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from vsplan.cases import paper_case
from vsplan.errors import StageInputError
from vsplan.logging import McapLogWriter
from vsplan.planning import PlanResult, plan_known_target, plan_planar_target
from vsplan.stages.plan_record import PLAN_RECORD, PlanInputs, read_plan, write_plan

CASE = paper_case()
K = CASE.intrinsics.K
SIZE = CASE.intrinsics.image_size


def _roundtrip(tmp_path, inputs: PlanInputs, d_star_hat: float) -> PlanInputs:
    path = tmp_path / "plan.mcap"
    with McapLogWriter(path, stage="plan") as log:
        write_plan(log, inputs, K_used=K, image_size=SIZE, d_star_hat=d_star_hat, alpha_px=50.0, repulsion=True,
                   planning_time_s=0.01, wMc_goal=np.eye(4))  # fmt: skip
    return read_plan(path)


def _assert_same_plan(a: PlanResult, b: PlanResult) -> None:
    for f in fields(PlanResult):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert x is not None and y is not None, f.name
            np.testing.assert_array_equal(np.asarray(y), np.asarray(x), err_msg=f.name)  # bit-exact (JSON repr)
        else:
            assert x == y, f.name


@pytest.mark.parametrize("method", ["known_target", "planar_target"])
def test_plan_result_round_trips_exactly(tmp_path, method):
    if method == "known_target":
        plan = plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE, max_iterations=300)
    else:
        plan = plan_planar_target(CASE.s_init, CASE.s_goal, K, SIZE, CASE.d_star, max_iterations=300)
    assert plan.steps > 100  # a real path (stopped by the cap to keep the test short)
    inputs = PlanInputs(method, CASE.s_init, CASE.s_goal, CASE.model_points, plan, 0.04)
    back = _roundtrip(tmp_path, inputs, CASE.d_star)
    assert back.method == method and back.plan_dt == 0.04
    np.testing.assert_array_equal(back.s_init, CASE.s_init)
    np.testing.assert_array_equal(back.model_points, CASE.model_points)
    _assert_same_plan(plan, back.plan)
    # every PlanResult array field is in the record, or is a scalar of /plan/result
    arrays = {f.name for f in fields(PlanResult) if isinstance(getattr(plan, f.name), np.ndarray)}
    assert arrays - {f.attr for f in PLAN_RECORD} <= {"K", "n_star"}


def test_no_plan_round_trips(tmp_path):
    inputs = PlanInputs("none", CASE.s_init, CASE.s_goal, CASE.model_points, None, 0.04)
    back = _roundtrip(tmp_path, inputs, 0.4)
    assert back.plan is None and back.method == "none"
    np.testing.assert_array_equal(back.s_goal, CASE.s_goal)


def test_missing_steps_are_named(tmp_path):
    from vsplan.stages.plan_record import PLAN_RESULT

    path = tmp_path / "plan.mcap"
    plan = plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE, max_iterations=50)
    with McapLogWriter(path, stage="plan") as log:
        full = tmp_path / "full.mcap"
        with McapLogWriter(full, stage="plan") as other:
            write_plan(other, PlanInputs("known_target", CASE.s_init, CASE.s_goal, CASE.model_points, plan, 0.04),
                       K_used=K, image_size=SIZE, d_star_hat=0.4, alpha_px=50.0, repulsion=True,
                       planning_time_s=0.0, wMc_goal=np.eye(4))  # fmt: skip
        from vsplan.logging import read_mcap

        msg = read_mcap(full, topics=["/plan/result"]).messages("/plan/result")[0][1]
        log.write("/plan/result", PLAN_RESULT, 0.0, msg)
    with pytest.raises(StageInputError, match=r"/plan/features has 0 messages, expected \d+"):
        read_plan(path)


def test_the_taught_desired_image_round_trips(tmp_path):
    """The teach record (frames, measured goal noise, the noise-free goal view) is written and read back as is."""
    ideal = CASE.s_goal + 0.01
    inputs = PlanInputs("none", CASE.s_init, CASE.s_goal, CASE.model_points, None, 0.04, 25, 0.0042, ideal)
    back = _roundtrip(tmp_path, inputs, 0.4)
    assert back.teach_frames == 25 and back.goal_noise_px == 0.0042
    np.testing.assert_array_equal(back.s_goal_noise_free, ideal)
    plain = _roundtrip(
        tmp_path / "one", PlanInputs("none", CASE.s_init, CASE.s_goal, CASE.model_points, None, 0.04), 0.4
    )
    assert plain.teach_frames == 1 and plain.goal_noise_px == 0.0 and plain.s_goal_noise_free is None
