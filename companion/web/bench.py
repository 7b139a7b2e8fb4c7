"""`companion bench`: what the commissioning page costs the frame path.

The same frames through the pipeline three ways, interleaved in rounds in one process:
without the page, with the page served but none open, and with one page open (a real
WebSocket client that shows every image, as the browser does). The ratios against the
first are the cost; the web thread's own time per image is reported beside them.
"""

from __future__ import annotations

import asyncio
import threading
import time
from dataclasses import dataclass

import numpy as np

from companion.config import Config
from companion.pipeline import Pipeline
from companion.sim import SyntheticScene
from companion.types import Frame
from companion.web import overlay
from companion.web.hub import WebHub
from companion.web.server import WebServer

MODES = ("no page", "page served, none open", "page open")
ROUNDS = 15


@dataclass
class WebCost:
    ms_per_frame: dict[str, float]  # wall time, the best round (least disturbed by others)
    cpu_ms_per_frame: dict[str, float]  # the frame thread's CPU time, median over rounds
    images: int  # images the open page received
    ms_per_image: float  # overlays + JPEG, in the web thread
    us_per_publish: float  # WebHub.publish, the frame path's whole share
    frames: int


class _Client:
    """A page: a WebSocket client in its own thread that acknowledges every image."""

    def __init__(self, url: str) -> None:
        self.url, self.images, self.stop = url, 0, threading.Event()
        self.connected = threading.Event()
        self.thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self.thread.start()
        self.connected.wait(10)

    async def _run(self) -> None:
        import aiohttp

        async with aiohttp.ClientSession() as s, s.ws_connect(self.url + "ws") as ws:
            self.connected.set()
            while not self.stop.is_set():
                try:
                    msg = await ws.receive(timeout=0.2)
                except TimeoutError:
                    continue
                if msg.type == aiohttp.WSMsgType.BINARY:
                    self.images += 1
                    await ws.send_str("shown")
                elif msg.type != aiohttp.WSMsgType.TEXT:
                    return

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)


def measure(n_frames: int, scene: SyntheticScene, config: Config) -> WebCost:
    """``config`` is the scene's (its camera and lasers); the page listens on any port."""
    config = config.replace("web", listen="127.0.0.1:0")
    frames = [(scene.render(i)[0], scene.attitude(i / config.camera.fps))
              for i in range(n_frames)]
    hub = WebHub(config, source=scene.scenario.name, mode="run")
    server = WebServer(hub, config.web.listen, config_path=None)
    server.start()
    times: dict[str, list[tuple[float, float]]] = {m: [] for m in MODES}
    client = None
    try:
        _pass(config, frames[:10], None)  # compiles the tokens' loop before any timing
        for _ in range(ROUNDS):
            for mode in MODES:
                if mode == "page open":
                    client = _Client(server.url)
                times[mode].append(_pass(config, frames, hub if mode != "no page" else None))
                if client is not None:
                    client.close()
        images = client.images if client is not None else 0
        snap = hub.latest
        cam = server._cam()
        t0 = time.perf_counter()
        for _ in range(20):
            overlay.jpeg(overlay.draw(snap, cam))
        per_image = (time.perf_counter() - t0) / 20
        pipeline = Pipeline(config)
        frame = Frame(0, 0.0, frames[0][0])
        m, e = pipeline.process(frame, frames[0][1])
        t0 = time.perf_counter()
        for _ in range(2000):
            hub.publish(pipeline, frame, m, e, 0.0)
        per_publish = (time.perf_counter() - t0) / 2000
    finally:
        server.stop()
    return WebCost({m: 1e3 * min(w for w, _ in v) for m, v in times.items()},
                   {m: 1e3 * float(np.median([c for _, c in v])) for m, v in times.items()},
                   images, 1e3 * per_image, 1e6 * per_publish, n_frames)


def _pass(config, frames, hub: WebHub | None) -> tuple[float, float]:
    """Wall and this thread's CPU seconds per frame."""
    pipeline = Pipeline(config)
    fps = config.camera.fps
    t0, c0 = time.perf_counter(), time.thread_time()
    for i, (image, att) in enumerate(frames):
        f0 = time.perf_counter()
        frame = Frame(i, i / fps, image)
        m, e = pipeline.process(frame, att)
        if hub is not None:
            hub.publish(pipeline, frame, m, e, time.perf_counter() - f0)
            hub.apply_changes(pipeline)
    n = len(frames)
    return (time.perf_counter() - t0) / n, (time.thread_time() - c0) / n


def render(cost: WebCost) -> str:
    wall, cpu = cost.ms_per_frame, cost.cpu_ms_per_frame
    rows = [f"| {m} | {wall[m]:.2f} | {wall[m] / wall['no page']:.3f} | {cpu[m]:.2f} | "
            f"{cpu[m] / cpu['no page']:.3f} |" for m in MODES]
    return "\n".join([
        "## Commissioning page",
        "",
        f"The pipeline on {cost.frames} frames of the clear scene, {ROUNDS} interleaved "
        "rounds, as fast as it goes; the open page is a WebSocket client taking every "
        "image it is sent. Wall: the best round; CPU: the frame thread's, median.",
        "",
        "| frame path | wall ms/frame | ratio | CPU ms/frame | ratio |",
        "|---|---|---|---|---|",
        *rows,
        "",
        f"The frame path's share, WebHub.publish: {cost.us_per_publish:.1f} µs per frame. "
        f"Web thread: {cost.ms_per_image:.1f} ms per image (overlays + JPEG); the open page "
        f"received {cost.images} images in its last round.",
        "",
    ])
