"""The unit file: systemd-analyze verify, and the settings the integrator relies on."""

from __future__ import annotations

import configparser
import ctypes.util
import json
import os
import re
import shutil
import socket
import stat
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


def _installed_copy(tmp_path: Path) -> Path:
    exe = Path(sys.executable).with_name("companion")
    copy = tmp_path / "companion.service"
    copy.write_text(UNIT.read_text().replace("/opt/companion/venv/bin/companion", str(exe)))
    return copy


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_security_exposure_at_most_2(tmp_path):
    r = subprocess.run(["systemd-analyze", "security", "--offline=true", "--no-pager",
                        str(_installed_copy(tmp_path))],
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+) (\w+)", r.stdout)
    assert m, r.stdout + r.stderr
    print(f"systemd-analyze security exposure: {m.group(1)} {m.group(2)}")
    assert float(m.group(1)) <= 2.0 and m.group(2) == "OK", r.stdout


def test_hardening_settings_present():
    s = unit()["Service"]
    assert s["CapabilityBoundingSet"] == "" and s["UMask"] == "0077"
    for key in ("ProtectClock", "ProtectKernelLogs", "ProtectHostname", "PrivateDevices",
                "RestrictNamespaces", "MemoryDenyWriteExecute"):
        assert s[key] == "yes", key
    assert s["ProtectProc"] == "invisible" and s["ProcSubset"] == "pid"
    assert s["IPAddressDeny"] == "any" and "localhost" in s["IPAddressAllow"].split()
    text = UNIT.read_text()
    for allow in ("char-video4linux", "char-ttyACM", "char-ttyUSB"):
        assert f"DeviceAllow={allow} rw" in text
    assert "-/dev/video0" in text and "-/dev/ttyACM0" in text and "-/dev/ttyAMA0" in text


# -- the real binary under the unit's process restrictions (tests/sandbox.py) ----------------
# Reproduced here: SystemCallFilter= (+ SystemCallErrorNumber=EPERM), RestrictAddressFamilies=,
# CapabilityBoundingSet= (empty), NoNewPrivileges=, MemoryDenyWriteExecute=, UMask=.
# Not reproducible without systemd as PID 1 (this machine has none): PrivateDevices= with
# DeviceAllow= and BindPaths= (a private /dev, a cgroup device program), IPAddressAllow= (a
# cgroup BPF program), ProtectProc=/ProcSubset=, ProtectSystem=/ProtectHome=/PrivateTmp=
# (mount namespaces), ProtectClock=/ProtectKernelLogs=/ProtectHostname=, User=companion;
# and no camera exists here (V4L2), so the file source stands in for it.

def _unit_value(key: str) -> list[str]:
    """All words of every ``key=`` line (systemd concatenates repeated list settings)."""
    words = []
    for line in UNIT.read_text().splitlines():
        if line.startswith(key + "="):
            words += line.split("=", 1)[1].split()
    return words


def _expand(group: str, seen: set[str] | None = None) -> set[str]:
    seen = set() if seen is None else seen
    out = subprocess.run(["systemd-analyze", "syscall-filter", "--no-pager", group],
                         capture_output=True, text=True, check=True, timeout=60).stdout
    calls = set()
    for line in out.splitlines()[1:]:
        word = line.strip()
        if not word or word.startswith("#"):
            continue
        if word.startswith("@"):
            if word not in seen:
                seen.add(word)
                calls |= _expand(word, seen)
        else:
            calls.add(word)
    return calls


def unit_policy() -> dict:
    """The unit's SystemCallFilter= and RestrictAddressFamilies=, as lists."""
    allowed: set[str] = set()
    for line in UNIT.read_text().splitlines():
        if not line.startswith("SystemCallFilter="):
            continue
        value = line.split("=", 1)[1]
        deny = value.startswith("~")  # a leading ~ makes the whole line a deny list
        calls = set()
        for entry in value.lstrip("~").split():
            calls |= _expand(entry) if entry.startswith("@") else {entry}
        allowed = allowed - calls if deny else allowed | calls
    families = [getattr(socket, f) for f in _unit_value("RestrictAddressFamilies")]
    return {"syscalls": sorted(allowed), "families": families}


needs_sandbox = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None or ctypes.util.find_library("seccomp") is None,
    reason="needs systemd-analyze (the filter's groups) and libseccomp")


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    path = tmp_path_factory.mktemp("policy") / "policy.json"
    p = unit_policy()
    assert "sched_setaffinity" not in p["syscalls"] and "openat" in p["syscalls"]
    path.write_text(json.dumps(p))
    return path


def sandboxed(policy: Path, *cmd: str) -> list[str]:
    return [sys.executable, str(Path(__file__).with_name("sandbox.py")), str(policy), "--",
            *cmd]


PROBE = """
import mmap, socket
for fam in (socket.AF_INET, socket.AF_INET6, socket.AF_UNIX):
    socket.socket(fam, socket.SOCK_DGRAM).close()
out = []
try:
    socket.socket(socket.AF_NETLINK, socket.SOCK_RAW)
except OSError as e:
    out.append("netlink:" + str(e.errno))
import os
try:
    os.sched_setaffinity(0, os.sched_getaffinity(0))
except OSError as e:
    out.append("affinity:" + str(e.errno))
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
except OSError as e:
    out.append("wx:" + str(e.errno))
caps = open("/proc/self/status").read().split("CapBnd:")[1].split()[0]
out.append("capbnd:" + caps)
out.append("umask:%o" % os.umask(0))
print(" ".join(out))
"""


@needs_sandbox
def test_sandbox_enforces_what_it_claims(policy):
    """The control: inside the sandbox what the unit forbids fails, what it keeps works."""
    r = subprocess.run(sandboxed(policy, sys.executable, "-c", PROBE), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    words = r.stdout.split()
    assert "affinity:1" in words  # ~@resources: EPERM
    assert "wx:1" in words or "wx:13" in words  # MemoryDenyWriteExecute
    assert any(w.startswith("netlink:") for w in words)  # not among the families
    assert "capbnd:0000000000000000" in words and "umask:77" in words


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    from companion.sim import SyntheticScene, write_dataset

    out = tmp_path_factory.mktemp("video")
    write_dataset(SyntheticScene("clear", seed=0), out, n_frames=40)
    return out


@needs_sandbox
@pytest.mark.parametrize("link", ["udp", "serial"])
def test_service_runs_under_the_units_restrictions(tmp_path, policy, video, link):
    """Camera stand-in (a video file, looped), UDP or a serial pty to a real pymavlink
    peer, sd_notify, the tlog and the recording, all under the unit's filter."""
    from mav_peer import Peer, free_udp_port, wait_for
    from service_harness import NotifySocket, mavlogdump

    if link == "udp":
        port = free_udp_port()
        peer = Peer(tmp_path, "--udpin", f"127.0.0.1:{port}", "--hb-hz", "2",
                    "--attitude-hz", "20", "--sim-state-hz", "5")
        conn = f"udpout:127.0.0.1:{port}"
    else:
        peer = Peer(tmp_path, "--pty", "--hb-hz", "2", "--attitude-hz", "20",
                    "--sim-state-hz", "5")
        conn = f"{peer.address},115200"
    notify = NotifySocket(tmp_path)
    cfg = tmp_path / "c.toml"
    cfg.write_text((video / "config.toml").read_text() + "\n[service]\nloop_video = true\n")
    tlog, rec = tmp_path / "s.tlog", tmp_path / "rec"
    err = open(tmp_path / "service.stderr", "w")  # noqa: SIM115
    proc = subprocess.Popen(
        sandboxed(policy, sys.executable, "-m", "companion", "run", "--config", str(cfg),
                  "--source", str(video / "video.avi"), "--mavlink", conn, "--tlog",
                  str(tlog), "--record", str(rec)),
        stdout=subprocess.DEVNULL, stderr=err, env={**os.environ, "NOTIFY_SOCKET": notify.path})
    try:
        assert wait_for(lambda: len(peer.messages("VISION_POSITION_ESTIMATE")) >= 5, 60.0), \
            (tmp_path / "service.stderr").read_text()
        assert notify.states("READY=1")
    finally:
        proc.terminate()
        code = proc.wait(15)
        err.close()
        peer.stop()
        notify.close()
    stderr = (tmp_path / "service.stderr").read_text()
    assert code == 0 and "Traceback" not in stderr and " ERROR " not in stderr, stderr
    assert stat.S_IMODE(tlog.stat().st_mode) == 0o600  # UMask=0077
    kinds = {line.split()[2] for line in mavlogdump(tlog)}
    assert {"HEARTBEAT", "VISION_POSITION_ESTIMATE"} <= kinds
    recorded = list(rec.iterdir())
    assert any(p.suffix == ".avi" and p.stat().st_size > 0 for p in recorded), recorded
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in recorded)
