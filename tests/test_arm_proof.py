"""deploy/arm_proof.py's verdict on an emulated replay (the proof itself runs only with
ARM_PROOF=1 in .ci/run: about an hour under qemu). Its comparison is what makes the proof
able to fail, so it is checked here on real replay CSVs: this machine's replay of a short
clip against itself, and against copies changed just past each tolerance."""

from __future__ import annotations

import copy
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("arm_proof", REPO / "deploy" / "arm_proof.py")
arm_proof = importlib.util.module_from_spec(_spec)
sys.modules["arm_proof"] = arm_proof  # its dataclasses look their module up
_spec.loader.exec_module(arm_proof)


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> tuple[list[dict], list[dict]]:
    work = tmp_path_factory.mktemp("arm-proof")
    path = arm_proof.reference_clip(work, 20)
    return arm_proof.read_csv(path / "amd64.csv"), arm_proof.read_csv(path / "truth.csv")


def test_the_same_replay_agrees_with_itself(clip):
    ref, truth = clip
    out = arm_proof.compare(ref, copy.deepcopy(ref), truth)
    assert out["flag_agreement"] == 1.0
    assert all(out[f"max_diff_{k}"] == 0.0 for k in arm_proof.TOLERANCE)
    assert out["velocity_rmse_mmps_arm"] == out["velocity_rmse_mmps_amd64"] < 5.0


@pytest.mark.parametrize("key", sorted(arm_proof.TOLERANCE))
def test_a_difference_past_the_tolerance_fails(clip, key):
    ref, truth = clip
    other = copy.deepcopy(ref)
    row = next(r for r in other if r[key])
    tol = arm_proof.TOLERANCE[key]
    row[key] = str(float(row[key]) + 0.9 * tol)
    arm_proof.compare(ref, other, truth)  # within: passes
    row[key] = str(float(row[key]) + 0.2 * tol)
    with pytest.raises(arm_proof.ProofFailed, match=key):
        arm_proof.compare(ref, other, truth)


def test_missing_estimates_and_flags_fail(clip):
    ref, truth = clip
    other = copy.deepcopy(ref)
    for r in other[: len(other) // 4]:
        r["u_mps"] = ""
    with pytest.raises(arm_proof.ProofFailed, match="u_mps"):
        arm_proof.compare(ref, other, truth)
    other = copy.deepcopy(ref)
    for r in other[:2]:
        r["line_ok"] = "0" if r["line_ok"] == "1" else "1"
    with pytest.raises(arm_proof.ProofFailed, match="flags agree"):
        arm_proof.compare(ref, other, truth)
    with pytest.raises(arm_proof.ProofFailed, match="rows"):
        arm_proof.compare(ref, other[:-1], truth)


def test_it_asks_for_an_arch():
    r = subprocess.run([sys.executable, str(REPO / "deploy" / "arm_proof.py")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--arch" in r.stderr
