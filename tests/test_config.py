import subprocess
import sys

import pytest
import yaml
from pydantic import ValidationError

from perception.config import Config, load_config
from perception.errors import ConfigError


def test_defaults_are_valid_and_complete():
    cfg = Config()
    assert cfg.scale.strides == (1, 2, 4, 8)
    t = cfg.traversability
    assert abs(t.w_s + t.w_r + t.w_c - 1) < 1e-12
    # τ = 0 for gravel, rock, water, vegetation, structure, vehicle, opening (DESIGN.md)
    assert all(t.tau[c] == 0.0 for c in (4, 5, 6, 7, 8, 9, 10))
    assert t.tau[1] > 0.5


def test_yaml_and_toml_load(tmp_path):
    y = tmp_path / "c.yaml"
    y.write_text("zones:\n  top_k: 5\n  lam: 0.5\n")
    cfg = load_config(y)
    assert cfg.zones.top_k == 5 and cfg.zones.lam == 0.5
    t = tmp_path / "c.toml"
    t.write_text("[traversability]\nd_res = 0.5\nalpha = 0.7\n")
    cfg = load_config(t)
    assert cfg.traversability.d_res == 0.5 and cfg.traversability.alpha == 0.7


@pytest.mark.parametrize(
    "text,match",
    [
        ("zones:\n  top_kk: 3\n", "top_kk"),
        ("bogus: 1\n", "bogus"),
        ("zones:\n  lam: 1.5\n", "zones.lam"),
        ("traversability:\n  w_s: 0.9\n", "must be 1"),
        ("traversability:\n  k: 4\n", "odd"),
        ("scale:\n  strides: [1, 1]\n", "distinct"),
        ("traversability:\n  tau: {42: 0.5}\n", "unknown class"),
        ("planner:\n  max_tilt_deg: 95\n", "max_tilt_deg"),
        ("zones: [1, 2\n", "parse"),
        ("traversability:\n  uncertified_max: 0.3\nzones:\n  ugv_min_T: 0.3\n", "ugv_min_T"),  # the UGV would drive on vetoed cells
        ("traversability:\n  uncertified_max: 0.5\n", "uncertified_max"),  # would pass the 0.5 veto
    ],
)
def test_invalid_configs_name_the_key(tmp_path, text, match):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(p)


def test_missing_file_and_bad_suffix(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.yaml")
    p = tmp_path / "c.ini"
    p.write_text("")
    with pytest.raises(ConfigError, match="must be"):
        load_config(p)


def test_settings_are_frozen():
    cfg = Config()
    with pytest.raises(ValidationError):
        cfg.zones.top_k = 7  # type: ignore[misc]


def test_config_dump_round_trips_through_cli(tmp_path):
    out = subprocess.run([sys.executable, "-m", "mission.cli", "config", "--dump"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    dumped = yaml.safe_load(out.stdout)
    p = tmp_path / "dumped.yaml"
    p.write_text(out.stdout)
    assert load_config(p) == Config()
    assert dumped["zones"]["top_k"] == Config().zones.top_k


def test_cli_maps_config_error_to_exit_code(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("zones:\n  lam: 7\n")
    out = subprocess.run([sys.executable, "-m", "mission.cli", "config", "--config", str(p)],
                         capture_output=True, text=True)
    assert out.returncode == 11
    assert out.stderr.count("\n") == 1 and "ConfigError" in out.stderr
