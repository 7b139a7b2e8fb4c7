"""Parameters of the commissioning page (config section [web], DESIGN.md)."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from companion.params import param


@dataclass(frozen=True)
class WebParams:
    listen: str = param(
        "127.0.0.1:8080", "HOST:PORT of the commissioning page served by `companion run`; "
        "empty for none. Any address other than loopback needs [web] token"
    )
    token: str = param(
        "", "secret the page asks for before any change (tuning, saving, pause); required "
        "when listen is not a loopback address"
    )
    state_dir: str = param(
        "/var/lib/companion", "the only directory whose files (tlogs, recordings) the page "
        "lets one download"
    )
    page_hz: float = param(
        10.0, "most images and data per second sent to one open page", lo=0.5, hi=60.0,
    )

    def __post_init__(self) -> None:
        if self.listen:
            host, _ = parse_listen(self.listen)
            if not is_loopback(host) and not self.token:
                raise ValueError(
                    f"[web] token: required when listen = {self.listen!r} is not a loopback "
                    "address (set a token, or listen on 127.0.0.1 and use an SSH tunnel)"
                )


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) into host and port; ValueError if malformed."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"listen = {text!r}: must be HOST:PORT, e.g. 127.0.0.1:8080")
    return host, int(port)


def is_loopback(host: str) -> bool:
    """Whether a listen host only accepts connections from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name other than localhost may resolve to anything
