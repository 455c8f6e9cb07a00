from pathlib import Path

import pytest

from mission.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", ["rehearsal", "px4-sitl", "field-example"])
def test_field_configs_load(name):
    cfg = load_config(ROOT / "field_configs" / f"{name}.yaml")
    assert cfg.camera.focal_x > 0 and cfg.planning.safe_height_m > 0
    assert cfg.rig.kind in ("five", "gimbal")


def test_field_example_is_a_real_quadcopter():
    cfg = load_config(ROOT / "field_configs" / "field-example.yaml")
    assert cfg.rig.kind == "gimbal" and cfg.vehicle.connection_url.startswith("serial://")
    assert cfg.camera.fx == 914.0 and cfg.camera.k1 != 0.0
    assert cfg.vehicle.battery_reserve_pct == 30.0 and cfg.bus.mode == "client"


def test_bad_key_and_value_name_file_key_and_expectation(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("planning:\n  omega: -1\nvehicle:\n  crusie_speed_m_s: 3\nrig:\n  kind: four\n")
    with pytest.raises(ConfigError) as exc:
        load_config(bad)
    msg = str(exc.value)
    assert str(bad) in msg
    assert "planning.omega: expected a number > 0" in msg
    assert "vehicle.crusie_speed_m_s: unknown key in vehicle" in msg
    assert "rig.kind: expected one of 'five' or 'gimbal'" in msg


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("planning: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(broken)
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(scalar)
