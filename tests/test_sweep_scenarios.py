"""Sweep scenarios: seeded and order-independent, accepted only with every mark inside both images."""

import numpy as np
import pytest

from vsplan.camera import image_margin
from vsplan.cases import paper_case
from vsplan.errors import ScenarioDrawError
from vsplan.geometry import inv_pose, matrix_to_rotvec, transform_points
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import sweep_config_from_dict

RANDOM = {
    "displacement": {"rotation_deg": {"range": [90, 180]}, "translation_mm": {"range": [0, 800]}},
    "target": {"side_mm": {"range": [100, 200]}, "tilt_deg": {"range": [0, 20]}, "extra_marks": {"range": [0, 3]}},
    "calibrate": {"intrinsics_error": {"range": [0, 0.4]}, "intrinsics_model": "independent",
                    "d_star_error": {"levels": [-0.2, 0.2]}, "hand_eye_translation_mm": 5,
                    "hand_eye_rotation_deg": 2},
    "faults": {"pixel_noise_px": {"range": [0, 0.5]}},
}  # fmt: skip


def _key(sc):
    return np.concatenate([sc.gMo.ravel(), sc.gMi.ravel(), sc.model_points.ravel(), sc.K_hat.ravel(),
                           sc.cMc_hat.ravel(), [sc.d_star_hat, sc.noise_px, sc.draws]])  # fmt: skip


def test_paper_displacement_with_the_paper_target_is_the_paper_case():
    sc = draw_scenario(sweep_config_from_dict({}), 0)
    case = paper_case()
    np.testing.assert_allclose(sc.gMi, case.gMi, atol=1e-15)
    np.testing.assert_allclose(sc.s_init, case.s_init, atol=1e-9)
    np.testing.assert_allclose(sc.s_goal, case.s_goal, atol=1e-9)
    assert sc.draws == 1 and sc.d_star == pytest.approx(0.4)
    assert sc.margins()[0] == pytest.approx(59.2, abs=0.1)  # docs/paper_case.md: 59 px


def test_same_seed_same_scenarios_in_any_order_different_seed_different():
    cfg = sweep_config_from_dict({"seed": 11, **RANDOM})
    forward = [_key(draw_scenario(cfg, i)) for i in range(6)]
    backward = [_key(draw_scenario(cfg, i)) for i in reversed(range(6))][::-1]
    for a, b in zip(forward, backward, strict=True):
        np.testing.assert_array_equal(a, b)
    more = sweep_config_from_dict({"seed": 11, "trials": 5000, **RANDOM})
    np.testing.assert_array_equal(_key(draw_scenario(more, 4)), forward[4])
    other = sweep_config_from_dict({"seed": 12, **RANDOM})
    for i in range(6):
        assert not np.array_equal(_key(draw_scenario(other, i)), forward[i])
    assert len({k.tobytes() for k in forward}) == 6


def test_calibration_stream_does_not_shift_the_geometry():
    geo = {k: v for k, v in RANDOM.items() if k in ("displacement", "target")}
    a = draw_scenario(sweep_config_from_dict({"seed": 3, **geo}), 2)
    b = draw_scenario(sweep_config_from_dict({"seed": 3, **RANDOM}), 2)
    np.testing.assert_array_equal(a.gMi, b.gMi)
    np.testing.assert_array_equal(a.model_points, b.model_points)
    assert np.allclose(a.K_hat, a.intrinsics.K) and not np.allclose(b.K_hat, b.intrinsics.K)


def test_accepted_scenarios_keep_every_mark_inside_both_images_and_rejections_are_counted():
    cfg = sweep_config_from_dict({"seed": 5, **RANDOM})
    size = cfg.camera.width, cfg.camera.height
    total = 0
    for i in range(8):
        sc = draw_scenario(cfg, i)
        K = sc.intrinsics.K
        for cMo in (sc.gMo, inv_pose(sc.gMi) @ sc.gMo):
            cP = transform_points(cMo, sc.model_points)
            assert np.all(cP[:, 2] >= cfg.acceptance.min_depth_m)
            p = cP[:, :2] / cP[:, 2:] * K[0, 0] + K[:2, 2]
            disk_px = K[0, 0] * 1e-3 * cfg.target.disk_radius_mm / cP[:, 2]
            assert np.all(image_margin(p, size) >= cfg.margin_px + disk_px)
        assert min(sc.margins()) >= cfg.margin_px
        assert 90 <= sc.rotation_deg <= 180 and 0 <= sc.translation_mm <= 800
        assert np.linalg.norm(matrix_to_rotvec(sc.gMi[:3, :3])) == pytest.approx(np.deg2rad(sc.rotation_deg))
        assert 4 <= sc.n_marks <= 7 and sc.model_points.shape == (sc.n_marks, 3)
        assert sum(sc.rejections.values()) == sc.draws - 1
        total += sc.draws
        # calibration: independent signs of size e on fx, fy, u0, v0; d* +-20 %; hand-eye 5 mm / 2 deg
        ratios = np.array([sc.K_hat[0, 0] / K[0, 0], sc.K_hat[1, 1] / K[1, 1], sc.K_hat[0, 2] / K[0, 2],
                           sc.K_hat[1, 2] / K[1, 2]])  # fmt: skip
        np.testing.assert_allclose(np.abs(ratios - 1), sc.intrinsics_error, atol=1e-12)
        assert sc.d_star_hat / sc.d_star == pytest.approx(1 + sc.d_star_error) and abs(sc.d_star_error) == 0.2
        assert np.linalg.norm(sc.cMc_hat[:3, 3]) == pytest.approx(0.005)
        assert np.rad2deg(np.linalg.norm(matrix_to_rotvec(sc.cMc_hat[:3, :3]))) == pytest.approx(2.0)
    assert total > 8 * 20  # large random rotations: most draws do not see the target


def test_impossible_distributions_raise_a_config_error():
    cfg = sweep_config_from_dict({"displacement": {"rotation_deg": 180, "axis": [1, 0, 0], "t_mm": [0, 0, 0]},
                                  "acceptance": {"max_draws": 50}})  # fmt: skip
    with pytest.raises(ScenarioDrawError, match="no scenario with every mark inside both images"):
        draw_scenario(cfg, 0)
