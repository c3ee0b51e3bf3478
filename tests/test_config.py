"""Config validation: unknown keys, wrong types, NaN and out-of-range values are refused by name."""

import pytest

from vsplan.config import ConfigError, config_from_dict, load_config


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"camera": {"fxx": 800}}, r"camera\.fxx: unknown key"),
        ({"bogus": 1}, r"bogus: unknown key"),
        ({"servo": {"gain": "fast"}}, r"servo\.gain: .*valid number"),
        ({"camera": {"fx": float("nan")}}, r"camera\.fx: must be a finite number"),
        ({"camera": {"fx": 0.0}}, r"camera\.fx: .*greater than 0"),
        ({"camera": {"fy": -800.0}}, r"camera\.fy: .*greater than 0"),
        ({"camera": {"width": 0}}, r"camera\.width: .*greater than 0"),
        ({"camera": {"u0": 700.0}}, r"principal point"),
        ({"scene": {"marks_m": [[0, 0], [0.1, 0], [0, 0.1]]}}, r"scene\.marks_m: .*at least 4 marks"),
        ({"scene": {"robot": "ur5"}}, r"scene\.robot"),
        ({"servo": {"method": "pbvs"}}, r"baseline without a plan"),
        ({"plan": {"method": "none"}}, r"needs a plan"),
        ({"faults": {"drop_fraction": 1.5}}, r"faults\.drop_fraction"),
    ],
)
def test_bad_values_are_named(data, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict(data, "x.toml")


def test_load_config_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="missing.toml: config file not found"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("camera = [1,\n")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_config(bad)
    nan = tmp_path / "nan.toml"
    nan.write_text("[camera]\nfx = nan\n")
    with pytest.raises(ConfigError, match=r"nan.toml: camera\.fx: must be a finite number"):
        load_config(nan)


def test_overrides_apply_and_are_validated(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[servo]\ntracking_gain = 0.5\n")
    cfg = load_config(f, {"servo.tracking_gain": 0.3, "seed": 4})
    assert cfg.servo.tracking_gain == 0.3 and cfg.seed == 4
    with pytest.raises(ConfigError, match=r"servo\.tracking_gain"):
        load_config(f, {"servo.tracking_gain": -1})


def test_defaults_are_the_paper_case():
    cfg = config_from_dict({})
    assert cfg.scene.displacement_t_mm == (300.0, 550.0, 120.0)
    assert cfg.scene.displacement_thetau_deg == (28.0, 78.0, 147.0)
    assert cfg.camera.principal_point == (320.0, 240.0)
