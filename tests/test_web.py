"""The commissioning page's server side: tuning, saving, token, confinement, replay pause.

Real parts: the aiohttp server on loopback in this process, raw HTTP from http.client,
the real Pipeline on the synthetic scene, `companion` as a subprocess for the exit codes.
"""

from __future__ import annotations

import http.client
import json
import os
import subprocess
import sys
import threading
import time

import pytest

from companion.bench.run import scenario_config
from companion.config import ConfigError, load_config
from companion.pipeline import Pipeline
from companion.sim import SyntheticScene, write_dataset
from companion.types import Frame
from companion.web import tuning
from companion.web.hub import Change, WebHub
from companion.web.server import WebServer


def _request(port: int, method: str, path: str, body: object = None,
             headers: dict | None = None) -> tuple[int, dict | bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    data = None if body is None else json.dumps(body)
    hdrs = {"Content-Type": "application/json", **(headers or {})}
    conn.request(method, path, body=data, headers=hdrs)
    r = conn.getresponse()
    raw = r.read()
    conn.close()
    try:
        return r.status, json.loads(raw)
    except ValueError:
        return r.status, raw


class _Loop:
    """The service loop's side of the hub for tests: applies changes between 'frames'."""

    def __init__(self, hub: WebHub, pipeline: Pipeline) -> None:
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.hub, self.pipeline = hub, pipeline
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            self.hub.apply_changes(self.pipeline)
            time.sleep(0.01)


@pytest.fixture
def served(tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    (state / "tlogs").mkdir()
    (state / "tlogs" / "a.tlog").write_bytes(b"\x00" * 100)
    (tmp_path / "secret.txt").write_text("SECRET-CONTENT")
    (state / "escape").symlink_to(tmp_path / "secret.txt")
    cfg_path = tmp_path / "companion.toml"
    cfg_path.write_text('[supervisor]\nsigma_min = 6.0\n[web]\ntoken = "s3cret"\n'
                        f'state_dir = "{state}"\n')
    config = load_config(cfg_path)
    hub = WebHub(config, source="test", mode="run")
    server = WebServer(hub, "127.0.0.1:0", config_path=cfg_path)
    server.start()
    loop = _Loop(hub, Pipeline(config))
    yield server, hub, loop.pipeline, cfg_path
    loop.stop.set()
    server.stop()


def test_change_needs_the_token_and_same_origin(served):
    server, hub, pipeline, _ = served
    body = {"section": "supervisor", "key": "sigma_min", "value": 9.0}
    status, j = _request(server.port, "POST", "/api/config", body)
    assert status == 403 and "token" in j["message"]
    status, j = _request(server.port, "POST", "/api/config", body, {"X-Token": "wrong"})
    assert status == 403
    status, j = _request(server.port, "POST", "/api/config", body,
                         {"X-Token": "s3cret", "Origin": "http://evil.example"})
    assert status == 403 and "another site" in j["message"]
    assert pipeline.sensor.supervisor.params.sigma_min == 6.0  # nothing changed
    status, j = _request(server.port, "POST", "/api/config", body, {"X-Token": "s3cret"})
    assert status == 200 and j["value"] == 9.0
    # applied live: the loop swapped in a supervisor with the new parameters
    assert pipeline.sensor.supervisor.params.sigma_min == 9.0
    assert hub.config.supervisor.sigma_min == 9.0


def test_bad_value_refused_with_the_check_config_message(served, tmp_path):
    server, hub, pipeline, _ = served
    status, j = _request(server.port, "POST", "/api/config",
                         {"section": "line", "key": "threshold_k", "value": -1},
                         {"X-Token": "s3cret"})
    bad = tmp_path / "bad.toml"
    bad.write_text("[line]\nthreshold_k = -1\n")
    with pytest.raises(ConfigError) as e:
        load_config(bad)
    assert status == 400 and j["message"] == str(e.value)
    status, j = _request(server.port, "POST", "/api/config",
                         {"section": "mavlink", "key": "source_system", "value": 1},
                         {"X-Token": "s3cret"})
    assert status == 400 and "not tunable" in j["message"]
    assert hub.config.line == load_config(None).line  # the service unharmed
    status, _ = _request(server.port, "GET", "/api/config")
    assert status == 200


def test_save_keeps_the_old_file(served):
    server, hub, pipeline, cfg_path = served
    old = cfg_path.read_text()
    _request(server.port, "POST", "/api/config",
             {"section": "rate", "key": "search_px", "value": 30.0}, {"X-Token": "s3cret"})
    status, j = _request(server.port, "POST", "/api/save", {}, {"X-Token": "s3cret"})
    assert status == 200 and ".bak" in j["message"]
    assert (cfg_path.parent / "companion.toml.bak").read_text() == old
    saved = load_config(cfg_path)
    assert saved.rate.search_px == 30.0 and saved.supervisor.sigma_min == 6.0
    assert saved.web.token == "s3cret"
    status, _ = _request(server.port, "POST", "/api/save", {})
    assert status == 403


@pytest.mark.parametrize("path", [
    "/files/../../secret.txt", "/files/%2e%2e/secret.txt", "/files/%2e%2e%2fsecret.txt",
    "/files//etc/passwd", "/files/%2fetc%2fpasswd", "/files/escape",
    "/files/tlogs/..%2f..%2fsecret.txt",
])
def test_no_file_outside_the_state_directory(served, path):
    server = served[0]
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.request("GET", path)  # sent as written: http.client does not normalise
    r = conn.getresponse()
    body = r.read()
    assert r.status in (403, 404), (path, r.status)
    assert b"SECRET-CONTENT" not in body and b"root:" not in body


def test_another_host_name_is_refused_on_loopback(served):
    server = served[0]
    status, j = _request(server.port, "GET", "/files/", headers={"Host": "evil.example"})
    assert status == 403 and "not this machine" in j["message"]
    status, _ = _request(server.port, "GET", "/files/", headers={"Host": "localhost:8080"})
    assert status == 200


def test_files_inside_are_served(served):
    server = served[0]
    status, j = _request(server.port, "GET", "/files/")
    assert j["files"] == ["tlogs/a.tlog"]  # the symlink is not listed
    status, body = _request(server.port, "GET", "/files/tlogs/a.tlog")
    assert status == 200 and body == b"\x00" * 100


def test_live_change_changes_the_verdict():
    """sigma_min at its maximum: the next frames' line ROI is never contrasted enough."""
    scene = SyntheticScene("clear", seed=0)
    config = scenario_config(scene)
    pipeline = Pipeline(config)
    hub = WebHub(config, source="synthetic", mode="run")
    verdicts = []
    for i in range(40):
        if i == 20:
            new, apply = tuning.prepare(hub.config, "supervisor", "sigma_min", 128.0)
            hub.changes.put(Change(new, apply))
            hub.apply_changes(pipeline)
        image, _ = scene.render(i)
        m, e = pipeline.process(Frame(i, i / config.camera.fps, image))
        hub.publish(pipeline, Frame(i, i / config.camera.fps, image), m, e, 0.0)
        verdicts.append(m.verdict.reason)
    assert verdicts[10:20].count("") == 10
    assert verdicts[21:].count("no pattern") == 19
    series = hub.series()
    assert len(series["t"]) == 40 and all(x is not None for x in series["line"][:20])


def test_listen_elsewhere_needs_a_token(tmp_path):
    r = subprocess.run([sys.executable, "-m", "companion", "run", "--web", "0.0.0.0:8080"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "[web] token" in r.stderr and "Traceback" not in r.stderr
    cfg = tmp_path / "c.toml"
    cfg.write_text('[web]\nlisten = "192.168.2.2:8080"\n')
    r = subprocess.run([sys.executable, "-m", "companion", "check-config", str(cfg)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "[web] token" in r.stderr
    cfg.write_text('[web]\nlisten = "192.168.2.2:8080"\ntoken = "x"\n')
    r = subprocess.run([sys.executable, "-m", "companion", "check-config", str(cfg)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_replay_web_pauses(tmp_path):
    import asyncio
    from unittest import mock

    import aiohttp

    import companion.web.replay as replay_mod
    from companion.web.replay import serve_replay

    out = write_dataset(SyntheticScene("clear", seed=1), tmp_path / "rec", n_frames=150)
    config = load_config(out / "config.toml").replace("web", listen="127.0.0.1:0",
                                                      state_dir=str(out))
    stop = threading.Event()
    servers = []
    real = replay_mod.start_page

    def keep(*a, **k):  # the real start_page; the test only keeps what it returns
        servers.append(real(*a, **k))
        return servers[-1]

    with mock.patch.object(replay_mod, "start_page", keep):
        t = threading.Thread(target=serve_replay, args=(out / "video.avi", config, None),
                             kwargs={"stop": stop}, daemon=True)
        t.start()
        deadline = time.monotonic() + 60
        while not servers and time.monotonic() < deadline:
            time.sleep(0.05)
    hub, server = servers[0]

    async def indexes(seconds: float) -> list[int]:
        seen = []
        async with aiohttp.ClientSession() as s, s.ws_connect(f"{server.url}ws") as ws:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                msg = await ws.receive(timeout=5)
                if msg.type == aiohttp.WSMsgType.TEXT:
                    st = json.loads(msg.data)
                    if "frame" in st:
                        seen.append(st["frame"]["index"])
                else:
                    assert msg.data[:2] == b"\xff\xd8"  # a JPEG
                    await ws.send_str("shown")
        return seen

    try:
        first = asyncio.run(indexes(1.5))
        assert first and first[-1] > first[0]
        status, j = _request(server.port, "POST", "/api/pause", {"paused": True})
        assert status == 200
        time.sleep(0.3)
        paused = asyncio.run(indexes(1.0))
        assert len(set(paused)) == 1
        _request(server.port, "POST", "/api/pause", {"paused": False})
        resumed = asyncio.run(indexes(1.0))
        assert resumed[-1] > paused[-1]
        status, body = _request(server.port, "GET", "/download/recording")
        assert status == 200 and len(body) == os.path.getsize(out / "video.avi")
    finally:
        stop.set()
        t.join(5)


def test_register_service_for_blueos(served):
    """BlueOS's helper GETs /register_service on every listening port (no token, no
    Origin) and lists the page from it; its ServiceMetadata needs these strings."""
    from importlib.metadata import version

    server = served[0]
    status, j = _request(server.port, "GET", "/register_service")
    assert status == 200
    for key in ("name", "description", "icon", "company", "version", "webpage", "api"):
        assert isinstance(j[key], str), key
    assert j["name"] and j["description"] and j["icon"].startswith("mdi-")
    assert j["version"] == version("rov-vision-companion")
    assert j["new_page"] is False and j["works_in_relative_paths"] is False
    status, _ = _request(server.port, "POST", "/register_service", {})
    assert status == 405  # read-only
