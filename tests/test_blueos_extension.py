"""The BlueOS extension (deploy/blueos/): the image built by build_image.sh and run as
BlueOS's Extensions Manager would run it.

Real parts: debootstrap and docker (the amd64 image, its base cached between runs under
/var/cache/rov-companion/), the container on the host's network with the permissions of its
own label (a temporary directory in place of /usr/blueos/extensions/rov-companion), the
synthetic scene, a pymavlink peer playing mavlink-router's UDP client endpoint on loopback
and sending SIM_STATE (a simulator, so the navigation messages are not withheld), HTTP
from http.client, `docker stop`, mavlogdump.py. Skipped, with the reason, where root,
debootstrap or a docker daemon is missing. The first-start script is also tested alone.
"""

from __future__ import annotations

import http.client
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest

from tests.mav_peer import Peer, free_udp_port, wait_for
from tests.service_harness import mavlogdump

REPO = Path(__file__).resolve().parents[1]
BUILD = REPO / "deploy" / "blueos" / "build_image.sh"
FIRST_START = REPO / "deploy" / "blueos" / "first_start.py"
# ROV_COMPANION_TEST_OPENCV=pypi tests the image of `build_image.sh --opencv pypi` instead
# (PyPI's OpenCV and numpy wheels, not Debian's packages as on the Pi; not run by CI).
OPENCV = os.environ.get("ROV_COMPANION_TEST_OPENCV", "debian")
IMAGE = f"rov-vision-companion:test-amd64{'' if OPENCV == 'debian' else '-' + OPENCV}"
BLUEOS_DATA = "/usr/blueos/extensions/rov-companion"
MAV_TYPE_ONBOARD_CONTROLLER = 18


# --- the first start, without docker ---------------------------------------------------


def _first_start(path: Path, **env: str) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("COMPANION_")}
    return subprocess.run([sys.executable, str(FIRST_START), str(path)], env={**clean, **env},
                          capture_output=True, text=True, timeout=60, check=True)


def test_first_start_writes_the_blueos_config_once(tmp_path):
    cfg = tmp_path / "companion.toml"
    out = _first_start(cfg).stdout
    data = tomllib.loads(cfg.read_text())
    token = data["web"]["token"]
    assert data["web"]["listen"] == "0.0.0.0:9271" and len(token) >= 20
    assert data["web"]["state_dir"] == str(tmp_path)
    assert data["service"]["mavlink"] == "udpin:127.0.0.1:14770"
    assert data["service"]["tlog"] == str(tmp_path / "tlogs" / "companion.tlog")
    assert "first start" in out and token in out and ":9271/" in out
    check = subprocess.run([sys.executable, "-m", "companion", "check-config", str(cfg)],
                           capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stderr
    # Not rewritten at the next start, whatever the environment says: the token stays.
    before = cfg.read_text()
    out = _first_start(cfg, COMPANION_MAVLINK="tcp:127.0.0.1:5777").stdout
    assert cfg.read_text() == before and "first start" not in out and token in out


def test_first_start_refuses_a_bad_override(tmp_path):
    cfg = tmp_path / "companion.toml"
    with pytest.raises(subprocess.CalledProcessError) as e:
        _first_start(cfg, COMPANION_WEB_LISTEN="nowhere")
    assert e.value.returncode == 2 and not cfg.exists()
    assert "[web] listen = 'nowhere'" in e.value.stderr and "not written" in e.value.stderr


# --- the image, with docker -----------------------------------------------------------


def _why_no_docker() -> str | None:
    if os.geteuid() != 0:
        return "needs root (debootstrap)"
    for tool in ("debootstrap", "docker"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed"
    try:
        info = subprocess.run(["docker", "info"], capture_output=True, timeout=30)
    except subprocess.TimeoutExpired:
        return "the docker daemon does not answer"
    if info.returncode != 0:
        return "the docker daemon does not answer"
    return None


def _docker(*args: str, timeout: float = 60, check: bool = True) -> str:
    r = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)
    if check and r.returncode != 0:
        raise AssertionError(f"docker {' '.join(args)}: {r.stderr.strip()}")
    return r.stdout


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        return s.getsockname()[1]


def _http(port: int, method: str, path: str, body: object = None,
          headers: dict | None = None) -> tuple[int, object]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request(method, path, body=None if body is None else json.dumps(body),
                     headers={"Content-Type": "application/json", **(headers or {})})
        r = conn.getresponse()
        raw = r.read()
    finally:
        conn.close()
    try:
        return r.status, json.loads(raw)
    except ValueError:
        return r.status, raw


@pytest.fixture(scope="module")
def image():
    why = _why_no_docker()
    if why:
        pytest.skip(f"BlueOS extension image: {why}")
    t0 = time.monotonic()
    r = subprocess.run([str(BUILD), "--platform", "linux/amd64", "--tag", IMAGE,
                        "--opencv", OPENCV],
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, f"build_image.sh failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    print(f"\nbuild_image.sh: {time.monotonic() - t0:.0f} s; "
          + " | ".join(line for line in r.stdout.splitlines()
                       if line.startswith("build_image.sh:")))
    return json.loads(_docker("image", "inspect", IMAGE))[0]


@pytest.fixture(scope="module")
def extension(image, tmp_path_factory):
    """The container as BlueOS runs it: the label's HostConfig as `docker run` flags."""
    tmp = tmp_path_factory.mktemp("blueos")
    data = tmp / "extension-data"  # BlueOS's /usr/blueos/extensions/rov-companion
    host = json.loads(image["Config"]["Labels"]["permissions"])["HostConfig"]
    flags = ["--network", host["NetworkMode"]]
    for bind in host.get("Binds", []):
        src, dst = bind.split(":", 1)
        flags += ["-v", f"{data if src == BLUEOS_DATA else src}:{dst}"]
    for rule in host.get("DeviceCgroupRules", []):
        flags += ["--device-cgroup-rule", rule]
    mav_port, web_port = free_udp_port(), _free_tcp_port()
    peer = Peer(tmp, "--udpout", f"127.0.0.1:{mav_port}", "--sim-state-hz", "10",
                "--hb-hz", "2", "--duration", "600")
    name = f"rov-companion-test-{os.getpid()}"
    ext = {"name": name, "data": data, "peer": peer, "web_port": web_port}
    _docker("rm", "-f", name, check=False)
    try:
        _docker("run", "-d", "--name", name, *flags,
                "-e", "COMPANION_SOURCE=synthetic",
                "-e", f"COMPANION_MAVLINK=udpin:127.0.0.1:{mav_port}",
                "-e", f"COMPANION_WEB_LISTEN=0.0.0.0:{web_port}", IMAGE)
        yield ext
    finally:
        peer.stop()
        print(f"\ncontainer log:\n{_logs(ext)[-3000:]}")
        _docker("rm", "-f", name, check=False)


def _logs(ext) -> str:
    r = subprocess.run(["docker", "logs", ext["name"]], capture_output=True, text=True,
                       timeout=30)
    return r.stdout + r.stderr


def _page_up(ext) -> bool:
    try:
        return _http(ext["web_port"], "GET", "/")[0] == 200
    except OSError:
        return False


def test_labels_are_blueos_extension_labels(image):
    labels = image["Config"]["Labels"]
    assert labels["version"] == version("rov-vision-companion")
    assert labels["requirements"] == "core >= 1.1"
    assert labels["type"] == "device-integration"
    for key in ("authors", "tags"):
        assert isinstance(json.loads(labels[key]), list), key
    for key in ("company", "links"):
        assert isinstance(json.loads(labels[key]), dict), key
    host = json.loads(labels["permissions"])["HostConfig"]
    assert host["NetworkMode"] == "host" and not host.get("Privileged")
    assert f"{BLUEOS_DATA}:/data" in host["Binds"] and "/dev:/dev" in host["Binds"]
    assert host["DeviceCgroupRules"] == ["c 81:* rmw"]  # Video4Linux only
    assert image["Architecture"] == "amd64"
    # Debian's OpenCV brings VTK, Qt, GDAL; Mesa's DRI drivers, LLVM and Z3 are left out
    # (841 MB measured on amd64; 1062 MB with them).
    assert 300e6 < image["Size"] < 950e6, image["Size"]


def test_first_start_config_on_the_bind_mount(extension):
    cfg = extension["data"] / "companion.toml"
    assert wait_for(cfg.exists, 60, 0.2), _logs(extension)
    data = tomllib.loads(cfg.read_text())
    assert data["web"]["listen"] == f"0.0.0.0:{extension['web_port']}"
    assert data["web"]["state_dir"] == "/data"
    assert data["service"]["tlog"] == "/data/tlogs/companion.tlog"
    assert data["service"]["source"] == "synthetic"
    token = data["web"]["token"]
    assert len(token) >= 20 and wait_for(lambda: token in _logs(extension), 30, 0.2)
    assert cfg.stat().st_uid == 1000  # the unprivileged user companion wrote it


def test_runs_unprivileged(extension):
    """Process 1 is `companion run` itself (docker stop's SIGTERM reaches it), as uid 1000
    in the group video, with no capability and no way to gain one."""
    assert wait_for(lambda: _page_up(extension), 90, 0.5), _logs(extension)
    status = dict(line.split(":", 1) for line in _docker(
        "exec", extension["name"], "cat", "/proc/1/status").splitlines() if ":" in line)
    cmdline = _docker("exec", extension["name"], "cat", "/proc/1/cmdline").split("\0")
    assert cmdline[:3] == ["/opt/companion/venv/bin/python3",
                           "/opt/companion/venv/bin/companion", "run"], cmdline
    assert status["Uid"].split() == ["1000"] * 4 and status["Gid"].split() == ["1000"] * 4
    assert "44" in status["Groups"].split()  # video
    for caps in ("CapInh", "CapPrm", "CapEff", "CapBnd", "CapAmb"):
        assert int(status[caps], 16) == 0, (caps, status[caps])
    assert status["NoNewPrivs"].strip() == "1"


def test_page_and_register_service(extension):
    assert wait_for(lambda: _page_up(extension), 90, 0.5), _logs(extension)
    status, page = _http(extension["web_port"], "GET", "/")
    assert status == 200 and b"<title>" in page
    status, j = _http(extension["web_port"], "GET", "/register_service")
    assert status == 200
    for key in ("name", "description", "icon", "company", "version", "webpage", "api"):
        assert isinstance(j[key], str), key
    assert j["version"] == version("rov-vision-companion") and j["icon"].startswith("mdi-")
    assert j["new_page"] is False


def test_mavlink_through_the_blueos_endpoint(extension):
    peer = extension["peer"]

    def heartbeats():
        return [m for m in peer.messages("HEARTBEAT")
                if m["fields"]["type"] == MAV_TYPE_ONBOARD_CONTROLLER]

    assert wait_for(heartbeats, 90, 0.2), _logs(extension)
    assert heartbeats()[0]["src"][1] == 197
    estimates = wait_for(lambda: peer.messages("VISION_POSITION_ESTIMATE"), 60, 0.2)
    assert estimates, _logs(extension)
    wait_for(lambda: len(peer.messages("VISION_POSITION_ESTIMATE")) >= 20, 30, 0.2)
    for m in peer.messages("VISION_POSITION_ESTIMATE"):
        f = m["fields"]
        assert m["src"][1] == 197 and f["usec"] > 0
        xyz = (f["x"], f["y"], f["z"])
        assert all(math.isfinite(v) and abs(v) < 50 for v in xyz), f
        assert all(math.isfinite(v) and abs(v) < math.pi + 1e-6
                   for v in (f["roll"], f["pitch"], f["yaw"])), f
    # The synthetic scene ("clear"): 0.2-0.4 m/s along the line, heading +-14 deg off it,
    # weaving +-10 cm (5 s period), so body sway within 0.4 sin 14 deg + 0.13 m/s;
    # altitude 0.6-1.0 m. The image's OpenCV measured them.
    speeds = wait_for(lambda: peer.messages("VISION_SPEED_ESTIMATE"), 30, 0.2)
    ranges = wait_for(lambda: peer.messages("DISTANCE_SENSOR"), 30, 0.2)
    assert len(speeds) >= 10 and len(ranges) >= 10, _logs(extension)
    for m in speeds:
        f = m["fields"]
        assert m["src"][1] == 197 and 0.1 < f["x"] < 0.5 and abs(f["y"]) < 0.3, f
        assert 0 < f["covariance"][0] < 0.01, f
    for m in ranges:
        f = m["fields"]
        assert m["src"][1] == 197 and f["orientation"] == 25, f  # MAV_SENSOR_ROTATION_PITCH_270
        assert 55 <= f["current_distance"] <= 105, f  # cm


def test_save_from_the_page_writes_the_bind_mount(extension):
    assert wait_for(lambda: _page_up(extension), 90, 0.5), _logs(extension)
    cfg = extension["data"] / "companion.toml"
    token = tomllib.loads(cfg.read_text())["web"]["token"]
    port = extension["web_port"]
    body = {"section": "rate", "key": "search_px", "value": 31.0}
    status, _ = _http(port, "POST", "/api/config", body)
    assert status == 403  # off loopback the token is required
    status, j = _http(port, "POST", "/api/config", body, {"X-Token": token})
    assert status == 200, j
    status, j = _http(port, "POST", "/api/save", {}, {"X-Token": token})
    assert status == 200 and "/data/companion.toml" in j["message"], j
    saved = tomllib.loads(cfg.read_text())
    assert saved["rate"]["search_px"] == 31.0 and saved["web"]["token"] == token
    assert (extension["data"] / "companion.toml.bak").exists()


def test_docker_stop_ends_it_cleanly_with_the_tlog(extension):
    assert wait_for(lambda: extension["peer"].messages("VISION_POSITION_ESTIMATE"), 90, 0.2)
    t0 = time.monotonic()
    _docker("stop", "-t", "10", extension["name"], timeout=30)
    took = time.monotonic() - t0
    state = json.loads(_docker("inspect", extension["name"]))[0]["State"]
    assert state["ExitCode"] == 0 and took < 5.0, (state, took, _logs(extension))
    tlogs = sorted((extension["data"] / "tlogs").glob("*.tlog*"))
    assert tlogs, list(extension["data"].rglob("*"))
    lines = mavlogdump(tlogs[-1], "HEARTBEAT,VISION_POSITION_ESTIMATE")
    assert any("VISION_POSITION_ESTIMATE" in line for line in lines)
    assert any("HEARTBEAT" in line for line in lines)
