"""Sweep config: distributions, unknown keys and bad values named, the shipped configs load."""

from pathlib import Path

import numpy as np
import pytest

from vsplan.config import ConfigError
from vsplan.sweep.sweep_config import ALL_METHODS, load_sweep_config, sweep_config_from_dict

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = ROOT / "configs" / "sweeps"


def test_defaults_are_the_paper_displacement_and_every_method():
    cfg = sweep_config_from_dict({})
    assert cfg.displacement.fixed_thetau_deg == (28.0, 78.0, 147.0)
    assert cfg.displacement.fixed_t_mm == pytest.approx((300.0, 550.0, 120.0))
    assert tuple(cfg.methods) == ALL_METHODS
    assert cfg.camera.focal_px == (800.0, 800.0) and cfg.margin_px == 20.0 and cfg.alpha_px == 50.0
    small = sweep_config_from_dict({"camera": {"width": 160, "height": 120}})
    assert small.camera.focal_px == (200.0, 200.0) and small.margin_px == 5.0 and small.alpha_px == 12.5


def test_distributions_number_range_levels():
    cfg = sweep_config_from_dict(
        {"target": {"side_mm": 120, "tilt_deg": {"range": [0, 10]}, "extra_marks": {"levels": [0, 3]}}}
    )
    rng = np.random.default_rng(0)
    assert cfg.target.side_mm.sample(rng) == 120.0 and cfg.target.side_mm.is_fixed
    tilts = [cfg.target.tilt_deg.sample(rng) for _ in range(200)]
    assert 0 <= min(tilts) and max(tilts) <= 10 and np.std(tilts) > 1
    assert {cfg.target.extra_marks.sample(rng) for _ in range(50)} == {0, 3}


@pytest.mark.parametrize(
    ("data", "where", "what"),
    [
        ({"trails": 10}, "trails", "unknown key"),
        ({"target": {"sidemm": 1}}, "target.sidemm", "unknown key"),
        ({"methods": ["planned_known", "ibvs"]}, "methods.1", "planned_known"),
        ({"methods": []}, "methods", "at least one method"),
        ({"methods": ["pbvs", "pbvs"]}, "methods", "twice"),
        ({"mode": "opengl"}, "mode", "projection"),
        ({"displacement": {"rotation_deg": {"range": [90, 200]}}}, "displacement.rotation_deg", "[0, 180]"),
        ({"displacement": {"rotation_deg": {"range": [120, 90]}}}, "displacement.rotation_deg", "low <= high"),
        (
            {"displacement": {"rotation_deg": {"value": 90, "range": [0, 1]}}},
            "displacement.rotation_deg",
            "exactly one",
        ),
        ({"displacement": {"thetau_deg": [0, 0, 90], "rotation_deg": 90}}, "displacement", "not both"),
        ({"displacement": {"axis": [0, 0, 0], "rotation_deg": 90}}, "displacement.axis", "zero"),
        ({"calibrate": {"intrinsics_error": {"levels": [0.1, 5.5]}}}, "calibrate.intrinsics_error", "(-0.9, 5)"),
        ({"calibrate": {"hand_eye_translation_mm": -1}}, "calibrate.hand_eye_translation_mm", "[0, 1000]"),
        ({"faults": {"pixel_noise_px": {"levels": []}}}, "faults.pixel_noise_px", "empty"),
        ({"faults": {"pixel_noise_px": {"range": [0, 60]}}}, "faults.pixel_noise_px", "[0, 50]"),
        ({"servo": {"gain": 0}}, "servo.gain", "greater than 0"),
        ({"trials": 0}, "trials", "greater than or equal to 1"),
        ({"target": {"tilt_deg": float("nan")}}, "target.tilt_deg", "finite"),
    ],
)
def test_config_errors_name_the_field(data, where, what):
    with pytest.raises(ConfigError) as exc:
        sweep_config_from_dict(data, "s.toml")
    msg = str(exc.value)
    assert msg.startswith(f"s.toml: {where}"), msg
    assert what in msg, msg


def test_load_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_sweep_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("trials = [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_sweep_config(bad)
    bad.write_text("[servo]\nmax_time = 3\n")
    with pytest.raises(ConfigError, match=r"servo\.max_time: unknown key"):
        load_sweep_config(bad)


def test_fingerprint_ignores_trials_only():
    a = sweep_config_from_dict({"trials": 10})
    assert a.fingerprint() == sweep_config_from_dict({"trials": 99, "batch_size": 3}).fingerprint()
    assert a.fingerprint() != sweep_config_from_dict({"trials": 10, "seed": 1}).fingerprint()


def test_shipped_sweep_configs_load():
    names = sorted(p.stem for p in SWEEPS.glob("*.toml"))
    assert {"paper_random_targets", "rotation_90_180", "optical_axis_180", "calibration_error"} <= set(names)
    paper = load_sweep_config(SWEEPS / "paper_random_targets.toml")
    assert paper.trials == 1000 and tuple(paper.methods) == ALL_METHODS and paper.mode == "projection"
    assert paper.displacement.fixed_thetau_deg == (28.0, 78.0, 147.0)
    assert paper.displacement.fixed_t_mm == (300.0, 550.0, 120.0)
    rot = load_sweep_config(SWEEPS / "rotation_90_180.toml")
    assert rot.displacement.rotation_deg.bounds() == (90.0, 180.0) and rot.displacement.axis == "random"
    axis = load_sweep_config(SWEEPS / "optical_axis_180.toml")
    assert axis.displacement.rotation_deg.bounds() == (180.0, 180.0) and axis.displacement.axis == (0.0, 0.0, 1.0)
    cal = load_sweep_config(SWEEPS / "calibration_error.toml")
    assert cal.calibrate.intrinsics_error.bounds() == (0.0, 0.4)
    assert cal.calibrate.d_star_error.bounds() == (0.0, 0.4)
    for name in names:
        load_sweep_config(SWEEPS / f"{name}.toml")
