"""Configuration: defaults file, validation messages, exit code 2, overrides."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from companion.config import SECTIONS, ConfigError, config_from_dict, dump_toml, load_config

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_FILE = ROOT / "config" / "companion.toml"


def companion(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion", *args], capture_output=True,
                          text=True, timeout=60, **kw)


def test_default_file_holds_every_key_with_its_default_and_a_comment():
    generated = companion("default-config").stdout
    assert DEFAULT_FILE.read_text() == generated, "regenerate: companion default-config"
    data = tomllib.loads(DEFAULT_FILE.read_text())
    assert set(data) == set(SECTIONS)
    assert load_config(DEFAULT_FILE) == load_config(None)
    lines = DEFAULT_FILE.read_text().splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.startswith("#"):
            assert lines[i - 1].startswith("# "), f"key without a comment: {line}"


def test_design_calibration_keys_are_read():
    c = config_from_dict({"camera": {"fx": 700.0, "distortion": [0.1, 0, 0, 0, 0]},
                          "lasers": {"slopes": [[0.01, 0.0]] * 4}})
    assert c.camera.fx == 700.0 and c.camera.distortion[0] == 0.1
    assert c.lasers.slopes[0] == [0.01, 0.0]
    assert c.camera.width == 640 and c.lasers.origins_m[0] == [-0.07, -0.07]


@pytest.mark.parametrize(
    ("data", "named"),
    [
        ({"camera": {"fx": -3.0}}, "camera.fx"),
        ({"camera": {"fx": "600"}}, "camera.fx"),
        ({"camera": {"width": 640.5}}, "camera.width"),
        ({"camera": {"distortion": [0.0, 0.0]}}, "camera.distortion"),
        ({"lasers": {"origins_m": [[0.0, 0.0]] * 3}}, "lasers.origins_m"),
        ({"lasers": {"slopes": [[0.0, "x"]] * 4}}, "lasers.slopes"),
        ({"camera": {"colour": 1}}, "camera.colour"),
        ({"kamera": {}}, "kamera"),
        ({"service": {"realtime": 1}}, "service.realtime"),
        ({"fusion": {"gate_probability": 2.0}}, "fusion.gate_probability"),
    ],
)
def test_bad_values_name_the_key(data, named):
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
        config_from_dict(data)


def test_a_retired_key_names_what_took_its_place():
    """An older release's key is not merely unknown: the message says what to set."""
    with pytest.raises(ConfigError, match=r"fusion\.jerk_noise_mps3.*snap_noise_mps4"):
        config_from_dict({"fusion": {"jerk_noise_mps3": 0.1}})


def test_bad_config_exits_2_with_one_line_naming_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\nfx = 0.0\n")
    r = companion("check-config", str(bad))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "camera.fx" in lines[0] and "0.0" in lines[0]
    r = companion("run", "--config", str(bad), "--source", "synthetic")
    assert r.returncode == 2 and "camera.fx" in r.stderr


def test_missing_and_broken_files_exit_2(tmp_path):
    r = companion("check-config", str(tmp_path / "nope.toml"))
    assert r.returncode == 2 and "not found" in r.stderr
    broken = tmp_path / "broken.toml"
    broken.write_text("[camera\nfx=")
    r = companion("check-config", str(broken))
    assert r.returncode == 2 and "not valid TOML" in r.stderr


def test_check_config_prints_effective_configuration(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[service]\nsource = "camera:1"\n')
    r = companion("check-config", str(f))
    assert r.returncode == 0
    printed = tomllib.loads(r.stdout)
    assert printed["service"]["source"] == "camera:1"
    assert printed["camera"]["fx"] == 600.0


def test_command_line_overrides_file(tmp_path):
    c = load_config(None).replace("service", source="synthetic:turbid")
    assert c.service.source == "synthetic:turbid"
    with pytest.raises(ConfigError, match="service.status_interval_s"):
        load_config(None).replace("service", status_interval_s=0.0)
    assert "[service]" in dump_toml(c)
