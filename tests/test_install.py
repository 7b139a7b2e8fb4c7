"""The install routes (issue 30): deploy/install.sh, Debian's numpy and OpenCV under a venv
with the system's packages, and one line for a module the base install may lack."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
INSTALL = REPO / "deploy" / "install.sh"


def _arm_proof():
    spec = importlib.util.spec_from_file_location("arm_proof", REPO / "deploy" / "arm_proof.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["arm_proof"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _without(module: str, *argv: str) -> subprocess.CompletedProcess:
    """`companion ARGV` in a process where ``module`` cannot be imported."""
    code = (f"import sys; sys.modules[{module!r}] = None\n"
            "from companion.cli import main\n"
            f"sys.exit(main({list(argv)!r}))")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=REPO)


def test_without_opencv_one_line_names_both_routes():
    r = _without("cv2", "check-config", str(REPO / "config" / "companion.toml"))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert "cv2" in lines[0] and "[opencv]" in lines[0] and "python3-opencv" in lines[0]


def test_bench_without_matplotlib_says_so_before_it_runs():
    r = _without("matplotlib", "bench", "--frames", "3", "--scenarios", "clear")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "companion: the module matplotlib is not installed; it comes with the extra 'bench': "
        "pip install 'rov-vision-companion[bench]'"]


def test_install_script_refuses_a_wrong_argument_in_one_line():
    for args in (["--opencv", "conda"], ["--frobnicate"]):
        r = subprocess.run(["sh", str(INSTALL), *args], capture_output=True, text=True,
                           timeout=30)
        assert r.returncode == 2
        assert len(r.stderr.strip().splitlines()) == 1 and "install.sh:" in r.stderr


def test_install_script_refuses_an_old_python(tmp_path):
    old = tmp_path / "python3.9"
    old.write_text("#!/bin/sh\necho Python 3.9.2\nexit 1\n")  # every question: too old
    old.chmod(0o755)
    r = subprocess.run(["sh", str(INSTALL), "--opencv", "pypi", "--prefix", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=30, env={**os.environ,
                                                                        "PYTHON": str(old)})
    assert r.returncode == 2 and "older than 3.11" in r.stderr and "BlueOS" in r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("apt-get") is None
                    or not Path("/usr/bin/python3").exists(),
                    reason="the Debian route needs root, apt-get and Debian's python3")
def test_the_debian_route_replays_as_the_pypi_route(tmp_path):
    """install.sh with Debian's numpy and OpenCV (the armhf route, here on amd64): the venv
    uses Debian's cv2, and its replay of a clip matches this venv's (PyPI's OpenCV) within
    the ARM proof's tolerances."""
    prefix = tmp_path / "opt"
    r = subprocess.run(["sh", str(INSTALL), "--opencv", "debian", "--prefix", str(prefix)],
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "/usr/lib/python3/dist-packages/cv2" in r.stdout
    companion = prefix / "venv" / "bin" / "companion"
    proof = _arm_proof()
    clip = proof.reference_clip(tmp_path, 40)
    out = subprocess.run([str(companion), "replay", str(clip / "video.avi"), "--config",
                          str(clip / "config.toml"), "--csv", str(tmp_path / "debian.csv")],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    figures = proof.compare(proof.read_csv(clip / "amd64.csv"),
                            proof.read_csv(tmp_path / "debian.csv"),
                            proof.read_csv(clip / "truth.csv"))
    assert figures["velocity_rmse_mmps_arm"] < 2.0
    assert abs(figures["velocity_rmse_mmps_arm"] - figures["velocity_rmse_mmps_amd64"]) < 0.2
