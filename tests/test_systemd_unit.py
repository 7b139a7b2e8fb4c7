"""The unit file: systemd-analyze verify, and the settings the integrator relies on."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "companion.service"


def unit() -> configparser.ConfigParser:
    p = configparser.ConfigParser(strict=False, interpolation=None)
    p.optionxform = str
    p.read(UNIT)
    return p


def test_unit_settings():
    s = unit()["Service"]
    assert s["Type"] == "notify"
    assert int(s["WatchdogSec"]) > 0
    assert s["Restart"] == "on-failure"
    assert s["User"] == "companion"
    assert set(s["SupplementaryGroups"].split()) >= {"dialout", "video"}
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp"):
        assert s[key] == "yes"
    assert s["ProtectSystem"] == "strict"
    assert "/etc/companion/companion.toml" in s["ExecStart"]
    assert s["ReadWritePaths"].startswith("/var/lib/companion")
    assert "companion" in s["StateDirectory"].split()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_analyze_verify(tmp_path):
    # The unit names the installed program (/opt/companion/venv/bin/companion); verify the
    # file as installed by pointing that one path at this checkout's entry point.
    exe = Path(sys.executable).with_name("companion")
    text = UNIT.read_text().replace("/opt/companion/venv/bin/companion", str(exe))
    assert text != UNIT.read_text()
    copy = tmp_path / "companion.service"
    copy.write_text(text)
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", str(copy)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "companion.service" not in r.stderr, r.stderr
