"""The commissioning page in a real browser: Debian's headless Chromium driven by Selenium.

One `companion run` (synthetic scene, a token set) in another process, a pymavlink peer
playing the autopilot (HEARTBEAT, ATTITUDE, EKF3's "fusing odometry"), and the page:
it loads, the image updates, a plot advances, the token is enforced, a bad value shows
the check-config message, a change is applied live and saved with a backup.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest
from mav_peer import Peer, free_udp_port, wait_for

from companion.config import ConfigError, load_config

CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--window-size=1400,1900")
TOKEN = "commission-me"
EKF_TEXT = "EKF3 IMU0 fusing odometry"

webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
    pytest.skip("Debian's chromium and chromium-driver are not installed (.ci/run installs "
                "them with apt-get)", allow_module_level=True)

from selenium.webdriver.chrome.service import Service as DriverService  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.common.keys import Keys  # noqa: E402


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("web")
    state = tmp / "state"
    state.mkdir()
    port = _free_tcp_port()
    udp = free_udp_port()
    peer = Peer(tmp, "--udpin", f"127.0.0.1:{udp}", "--attitude-hz", "20", "--duration",
                "600", "--statustext", EKF_TEXT)
    cfg = tmp / "companion.toml"
    cfg.write_text(f'[web]\ntoken = "{TOKEN}"\nstate_dir = "{state}"\n')
    err = open(tmp / "service.stderr", "w")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion", "run", "--config", str(cfg), "--web",
         f"127.0.0.1:{port}", "--mavlink", f"udpout:127.0.0.1:{udp}", "--tlog",
         str(state / "service.tlog")], stderr=err)
    url = f"http://127.0.0.1:{port}/"

    def up() -> bool:
        try:
            return urllib.request.urlopen(url + "api/config", timeout=2).status == 200
        except OSError:
            return False

    try:
        assert wait_for(up, 180, 0.5), (tmp / "service.stderr").read_text()
        yield url, cfg, tmp
    finally:
        proc.terminate()
        proc.wait(10)
        err.close()
        peer.stop()


@pytest.fixture(scope="module")
def page(service):
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in FLAGS:
        options.add_argument(flag)
    profile = tempfile.mkdtemp(prefix="chromium-")
    options.add_argument(f"--user-data-dir={profile}")
    driver = webdriver.Chrome(service=DriverService(str(CHROMEDRIVER)), options=options)
    driver.get(service[0])
    yield driver
    driver.quit()
    shutil.rmtree(profile, ignore_errors=True)


def _stats(page) -> dict:
    return page.execute_script("return window.pageStats")


def _until(page, predicate, timeout: float = 20.0):
    return wait_for(lambda: predicate(page), timeout, 0.2)


def _text(page, element_id: str) -> str:
    """An element's text, read in the page (elements redrawn every update go stale)."""
    return page.execute_script(
        f"const e = document.getElementById('{element_id}'); return e ? e.textContent : ''")


def _set_key(page, section: str, key: str, value: str) -> str:
    """Type a value into a key's field, leave it; returns the page's message."""
    page.execute_script("document.getElementById('message').textContent = ''")
    field = page.find_element(By.ID, f"key-{section}-{key}")
    field.send_keys(Keys.CONTROL, "a")  # select and overwrite (clear() fires a change)
    field.send_keys(value + Keys.TAB)
    assert _until(page, lambda p: p.find_element(By.ID, "message").text), "no message"
    return page.find_element(By.ID, "message").text


def test_page_loads(page):
    assert "ROV vision companion" in page.title
    assert _until(page, lambda p: p.find_elements(By.ID, "key-supervisor-sigma_min"))
    assert _until(page, lambda p: _stats(p)["states"] > 0)
    assert len(page.find_elements(By.CSS_SELECTOR, "#plots .uplot")) == 6


def test_image_updates(page):
    assert _until(page, lambda p: _stats(p)["images"] > 0)
    before = _stats(page)
    # new images keep coming (10 a second on an idle machine; the wait allows a busy one)
    assert _until(page, lambda p: _stats(p)["images"] >= before["images"] + 5, 30)
    assert _stats(page)["lastFrame"] > before["lastFrame"]
    # naturalWidth reads 0 while the next image is being swapped in: wait for a loaded one
    width = load_config(None).camera.width
    assert _until(page, lambda p: p.execute_script(
        "return document.getElementById('camera').naturalWidth") == width)


def test_plot_advances_and_link_is_shown(page, service):
    plot = page.find_elements(By.CSS_SELECTOR, "#plots .uplot")[0]
    assert _until(page, lambda p: (_stats(p).get("rows") or 0) > 20)
    t0, png0 = _stats(page)["lastT"], plot.screenshot_as_png
    assert _until(page, lambda p: _stats(p)["lastT"] > t0 + 1.0, 30)
    assert plot.screenshot_as_png != png0  # the curve moved on the screen
    assert _until(page, lambda p: EKF_TEXT in _text(p, "texts"), 30)
    link = _text(page, "link")
    assert "up" in link and "system 1 component 1" in link and EKF_TEXT in link
    time.sleep(8.0)  # some seconds of plots for the picture
    shot = service[2] / "commissioning-page.png"
    page.save_screenshot(str(shot))
    if os.environ.get("WEB_SCREENSHOT"):
        shutil.copy(shot, os.environ["WEB_SCREENSHOT"])
    assert shot.stat().st_size > 50_000


def test_token_is_enforced(page, service):
    page.find_element(By.ID, "token").clear()
    msg = _set_key(page, "supervisor", "sigma_min", "9")
    assert "wrong or missing token" in msg
    assert load_config(service[1]).supervisor.sigma_min != 9.0
    with urllib.request.urlopen(service[0] + "api/config") as r:
        assert b'"key": "sigma_min", "value": 9.0' not in r.read()
    page.find_element(By.ID, "save").click()
    assert _until(page, lambda p: "token" in p.find_element(By.ID, "message").text)


def test_bad_value_shows_its_message(page, service):
    page.find_element(By.ID, "token").send_keys(TOKEN)
    msg = _set_key(page, "line", "threshold_k", "-1")
    bad = service[2] / "bad.toml"
    bad.write_text("[line]\nthreshold_k = -1\n")
    with pytest.raises(ConfigError) as e:
        load_config(bad)
    assert msg == str(e.value)
    assert "error" in page.find_element(By.ID, "message").get_attribute("class")
    assert _until(page, lambda p: _stats(p)["images"] > 0)  # the service unharmed
    before = _stats(page)["lastFrame"]
    assert _until(page, lambda p: _stats(p)["lastFrame"] > before)


def test_change_is_applied_and_saved(page, service):
    cfg = service[1]
    old = cfg.read_text()
    original = page.find_element(By.ID, "key-supervisor-sigma_min").get_attribute("value")
    msg = _set_key(page, "supervisor", "sigma_min", "128")
    assert "applied live" in msg
    # a line ROI is never that contrasted: the next frames' verdict says so
    assert _until(page, lambda p: "no pattern" in _text(p, "verdict-text"))
    page.find_element(By.ID, "save").click()
    assert _until(page, lambda p: "saved" in p.find_element(By.ID, "message").text)
    assert load_config(cfg).supervisor.sigma_min == 128.0
    assert load_config(cfg).web.token == TOKEN
    assert (cfg.parent / (cfg.name + ".bak")).read_text() == old
    assert "applied live" in _set_key(page, "supervisor", "sigma_min", original)
    assert _until(page, lambda p: "pattern present" in
                  _text(p, "verdict-text"))
