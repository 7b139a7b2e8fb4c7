"""The commissioning page (DESIGN.md "Commissioning view"): live view, plots, tuning."""

from __future__ import annotations

import logging
from pathlib import Path

from companion.config import Config
from companion.web.hub import WebHub

log = logging.getLogger("companion.web")


def start_page(config: Config, *, source: str, mode: str, config_path: Path | None
               ) -> tuple[WebHub | None, object | None]:
    """The hub and the started server for ``[web] listen``; (None, None) when it is empty
    or the address cannot be bound (logged: the sensor runs on without its page)."""
    listen = config.web.listen
    if not listen:
        return None, None
    from companion.web.server import WebServer  # aiohttp only when a page is served

    hub = WebHub(config, source=source, mode=mode)
    server = WebServer(hub, listen, config_path=config_path)
    try:
        server.start()
    except OSError as e:
        log.warning("commissioning page on %s not started: %s; the sensor runs on", listen, e)
        return None, None
    log.info("commissioning page on %s", server.url)
    return hub, server
