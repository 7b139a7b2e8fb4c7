"""The commissioning page's HTTP and WebSocket server (aiohttp), in its own thread.

The event loop runs in a daemon thread, so nothing here runs on the frame path. Each open
page gets, at most ``[web] page_hz`` times a second and only after it has shown the
previous image (a slow link gets fewer), one JSON state message and one JPEG.
Changes (tuning, saving, pausing) need ``[web] token`` when one is set and a same-origin
request; downloads are confined to ``[web] state_dir``.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
import threading
from importlib.metadata import PackageNotFoundError, metadata
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from companion import __version__
from companion.config import ConfigError, dump_toml
from companion.vision.camera import CameraModel
from companion.web import overlay, tuning
from companion.web.files import FileRefused, confined
from companion.web.hub import SHED_PAGE_HZ, Change, WebHub
from companion.web.params import is_loopback, parse_listen

log = logging.getLogger("companion.web")
STATIC = Path(__file__).parent / "static"
APPLY_TIMEOUT_S = 5.0


class WebServer:
    """Serve the page for one :class:`WebHub`; :meth:`start` returns once it listens."""

    def __init__(self, hub: WebHub, listen: str, *, config_path: Path | None) -> None:
        self.hub = hub
        self.host, self.port = parse_listen(listen)
        self.config_path = config_path
        p = hub.config.web
        self.token, self.state_dir, self.period = p.token, Path(p.state_dir), 1.0 / p.page_hz
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._thread: threading.Thread | None = None
        self._camera: tuple[Any, CameraModel] | None = None

    # --- life cycle -------------------------------------------------------------------

    def start(self) -> None:
        """Bind and serve in a new thread; OSError (e.g. address in use) if it cannot."""
        ready = threading.Event()
        failure: list[BaseException] = []
        self._thread = threading.Thread(target=self._serve, args=(ready, failure),
                                        name="web", daemon=True)
        self._thread.start()
        ready.wait()
        if failure:
            raise failure[0]

    def _serve(self, ready: threading.Event, failure: list[BaseException]) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            self._runner = web.AppRunner(self._app(), access_log=None)
            loop.run_until_complete(self._runner.setup())
            site = web.TCPSite(self._runner, self.host, self.port)
            loop.run_until_complete(site.start())
            self.port = self._runner.addresses[0][1]  # the bound port (listen port 0 = any)
        except BaseException as e:  # noqa: BLE001 - handed to start()
            failure.append(e)
            ready.set()
            loop.close()
            return
        ready.set()
        loop.run_forever()
        loop.run_until_complete(self._runner.cleanup())
        loop.close()

    def stop(self) -> None:
        if self._loop is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(2.0)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    @web.middleware
    async def _loopback_host(self, request: web.Request, handler):
        """On loopback, a Host header naming another machine is refused: a web page whose
        name an attacker re-points to 127.0.0.1 (DNS rebinding) cannot read through it."""
        name = urlsplit(f"//{request.host}").hostname or ""
        if is_loopback(self.host) and not is_loopback(name):
            return _error(403, f"refused: host {request.host!r} is not this machine")
        return await handler(request)

    def _app(self) -> web.Application:
        app = web.Application(client_max_size=64 * 1024, middlewares=[self._loopback_host])
        app.router.add_get("/", self._index)
        app.router.add_static("/static/", STATIC)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/api/config", self._get_config)
        app.router.add_post("/api/config", self._set_key)
        app.router.add_post("/api/save", self._save)
        app.router.add_post("/api/pause", self._pause)
        app.router.add_get("/download/config", self._download_config)
        app.router.add_get("/download/{name}", self._download_latest)
        app.router.add_get("/files/", self._list_files)
        app.router.add_get("/files/{path:.+}", self._file)
        app.router.add_get("/register_service", self._register_service)
        return app

    # --- pages and live data ----------------------------------------------------------

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html")

    async def _register_service(self, request: web.Request) -> web.Response:
        """What BlueOS's helper reads from every listening port to list an extension's page
        in its menu (docs/blueos.md). Read-only, so no token; nothing in it is secret."""
        return web.json_response(register_service())

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096)
        await ws.prepare(request)
        loop = asyncio.get_running_loop()
        shown = asyncio.Event()
        shown.set()
        reader = asyncio.create_task(self._acks(ws, shown))
        last_t: float | None = None
        last_index = -1
        try:
            while not ws.closed:
                t0 = loop.time()
                await shown.wait()
                shown.clear()
                snap = self.hub.latest
                state = self._state(snap, last_t)
                if state["series"]["t"]:
                    last_t = state["series"]["t"][-1]
                await ws.send_str(json.dumps(state, allow_nan=False))
                shed = self.hub.shed_page
                if snap is not None and snap.frame.index != last_index:
                    last_index = snap.frame.index
                    image = snap.frame.image if shed else overlay.draw(snap, self._cam())
                    await ws.send_bytes(overlay.jpeg(image))
                else:
                    shown.set()  # no new image: nothing to wait for
                period = max(self.period, 1.0 / SHED_PAGE_HZ) if shed else self.period
                await asyncio.sleep(max(0.0, period - (loop.time() - t0)))
        except ConnectionError:
            pass
        finally:
            reader.cancel()
        return ws

    async def _acks(self, ws: web.WebSocketResponse, shown: asyncio.Event) -> None:
        async for msg in ws:
            if msg.type == WSMsgType.TEXT and msg.data == "shown":
                shown.set()

    def _cam(self) -> CameraModel:
        cfg = self.hub.config.camera
        if self._camera is None or self._camera[0] is not cfg:
            self._camera = (cfg, CameraModel(cfg))
        return self._camera[1]

    def _state(self, snap, since_t: float | None) -> dict[str, Any]:
        hub = self.hub
        out: dict[str, Any] = {
            "mode": hub.mode, "source": hub.source, "state": hub.state,
            "paused": hub.paused.is_set(), "processed": hub.processed,
            "counters": hub.status(), "series": hub.series(since_t),
            "link": _link(hub.link_stats() if hub.link_stats else None),
            "token_required": bool(self.token),
        }
        if snap is not None:
            m, e = snap.m, snap.est
            sp = hub.config.supervisor
            out["frame"] = {
                "index": snap.frame.index, "t": snap.frame.t,
                "latency_ms": 1e3 * snap.latency_s,
                "verdict": {"image_usable": m.verdict.image_usable,
                            "pattern_present": m.verdict.pattern_present,
                            "reason": m.verdict.reason},
                "estimate": {k: _num(getattr(e, k)) for k in (
                    "u", "v", "altitude_m", "line_offset_m", "line_angle_rad", "confidence",
                    "altitude_quality", "reset_counter")},
                "gates": {k: getattr(e, k) for k in ("speed_ok", "altitude_ok", "line_ok",
                                                    "supervisor_ok")},
                "channels": {"tokens": m.tokens.ok, "n_tokens": m.tokens.n_tokens,
                             "n_inliers": m.tokens.n_inliers, "rate": m.rate.ok,
                             "correlation": _num(m.rate.correlation),
                             "lasers": m.altimeter.ok, "n_spots": m.altimeter.n_spots,
                             "line_patches": m.line.n_centroids},
                "histograms": overlay.histograms(snap, sp.line_roi_px),
                "thresholds": {"sigma_min": sp.sigma_min, "rho_max": sp.rho_max},
            }
        return out

    # --- changes ----------------------------------------------------------------------

    def _refuse(self, request: web.Request) -> web.Response | None:
        """A response refusing a change without the token or from another site, else None."""
        origin = request.headers.get("Origin")
        if origin and urlsplit(origin).netloc != request.host:
            return _error(403, f"refused: request from another site ({origin})")
        if self.token:
            given = request.headers.get("X-Token", "")
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return _error(403, "refused: wrong or missing token ([web] token)")
        return None

    async def _get_config(self, request: web.Request) -> web.Response:
        return web.json_response({"keys": tuning.keys(self.hub.config),
                                  "config_path": str(self.config_path or "")})

    async def _set_key(self, request: web.Request) -> web.Response:
        refused = self._refuse(request)
        if refused is not None:
            return refused
        try:
            body = await request.json()
            section, key, value = body["section"], body["key"], body["value"]
        except (ValueError, KeyError, TypeError):
            return _error(400, "refused: expected JSON {section, key, value}")
        loop = asyncio.get_running_loop()
        try:
            config, apply = await loop.run_in_executor(
                None, tuning.prepare, self.hub.config, str(section), str(key), value)
        except ConfigError as e:
            return _error(400, str(e))
        change = Change(config, apply)
        self.hub.changes.put(change)
        if not await loop.run_in_executor(None, change.done.wait, APPLY_TIMEOUT_S):
            return _error(503, "not applied: the processing loop did not take the change")
        value = getattr(getattr(self.hub.config, section), key)
        where = "applied live" if apply else "kept; takes effect at the next start"
        return web.json_response({"ok": True, "section": section, "key": key, "value": value,
                                  "message": f"{section}.{key} = {value!r}: {where}"})

    async def _save(self, request: web.Request) -> web.Response:
        refused = self._refuse(request)
        if refused is not None:
            return refused
        if self.config_path is None:
            return _error(400, "not saved: the service was started without --config FILE")
        try:
            backup = tuning.save(self.hub.config, self.config_path)
        except OSError as e:
            return _error(500, f"not saved: {self.config_path}: {e.strerror or e}")
        kept = f"; old file kept as {backup}" if backup else ""
        return web.json_response({"ok": True, "message": f"saved {self.config_path}{kept}"})

    async def _pause(self, request: web.Request) -> web.Response:
        refused = self._refuse(request)
        if refused is not None:
            return refused
        if self.hub.mode != "replay":
            return _error(400, "only a replay can be paused")
        try:
            paused = bool((await request.json())["paused"])
        except (ValueError, KeyError, TypeError):
            return _error(400, "refused: expected JSON {paused}")
        (self.hub.paused.set if paused else self.hub.paused.clear)()
        return web.json_response({"ok": True, "paused": paused})

    # --- downloads --------------------------------------------------------------------

    async def _download_config(self, request: web.Request) -> web.Response:
        return web.Response(text=dump_toml(self.hub.config), content_type="application/toml",
                            headers={"Content-Disposition":
                                     'attachment; filename="companion.toml"'})

    async def _download_latest(self, request: web.Request) -> web.StreamResponse:
        find = self.hub.downloads.get(request.match_info["name"])
        path = find() if find is not None else None
        if path is None:
            return _error(404, f"no {request.match_info['name']} to download")
        return self._send_file(str(Path(path).resolve()))

    async def _list_files(self, request: web.Request) -> web.Response:
        root = self.state_dir
        if not root.is_dir():
            return web.json_response({"state_dir": str(root), "files": []})
        files = sorted(str(p.relative_to(root)) for p in root.rglob("*")
                       if p.is_file() and not p.is_symlink())
        return web.json_response({"state_dir": str(root), "files": files})

    async def _file(self, request: web.Request) -> web.StreamResponse:
        return self._send_file(request.match_info["path"])

    def _send_file(self, name: str) -> web.StreamResponse:
        try:
            path = confined(self.state_dir, name)
        except FileRefused as e:
            return _error(e.status, str(e))
        return web.FileResponse(path, headers={
            "Content-Disposition": f'attachment; filename="{path.name}"'})


def register_service() -> dict[str, Any]:
    """BlueOS's service metadata (its helper's ServiceMetadata): shown in BlueOS's menu, the
    page opened in an iframe at this port's root (its links are absolute, so not through
    BlueOS's relative-path proxy)."""
    version, webpage = _package()
    return {
        "name": "ROV vision companion",
        "description": "Line offset and heading, ground velocity and laser altitude from a "
                       "downward camera and four lasers, sent to ArduSub over MAVLink: the "
                       "commissioning page",
        "icon": "mdi-camera-iris",
        "company": "ROV vision companion",
        "version": version,
        "webpage": webpage,
        "new_page": False,
        "works_in_relative_paths": False,
        "api": "",
    }


def _package() -> tuple[str, str]:
    """The installed package's version and home page ('' when its metadata names none);
    the source's version when it is not installed."""
    try:
        meta = metadata("rov-vision-companion")
    except PackageNotFoundError:
        return __version__, ""
    urls = [u.split(",", 1)[-1].strip() for u in meta.get_all("Project-URL") or []]
    return meta["Version"], meta.get("Home-page") or (urls[0] if urls else "")


def _error(status: int, message: str) -> web.Response:
    return web.json_response({"ok": False, "message": message}, status=status)


def _num(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _link(stats: dict | None) -> dict[str, Any] | None:
    if stats is None:
        return None
    keep = ("link_open", "link_up", "autopilot", "delivering", "status_text", "sent",
            "received", "autopilot_heartbeat", "autopilot_texts", "ekf_odometry", "tlog")
    return json.loads(json.dumps({k: stats.get(k) for k in keep}, default=str))
