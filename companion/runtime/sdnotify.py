"""systemd's notification protocol (sd_notify) over $NOTIFY_SOCKET, without libsystemd."""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends READY=1, WATCHDOG=1, STATUS=..., STOPPING=1; does nothing outside systemd."""

    def __init__(self) -> None:
        self._addr = os.environ.get("NOTIFY_SOCKET", "")
        if self._addr.startswith("@"):  # abstract namespace
            self._addr = "\0" + self._addr[1:]
        self._sock: socket.socket | None = None
        if self._addr:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.setblocking(False)  # a full queue must drop a ping, not stall the loop
        usec = os.environ.get("WATCHDOG_USEC", "")
        pid = os.environ.get("WATCHDOG_PID", "")
        enabled = usec.isdigit() and (not pid or pid == str(os.getpid()))
        self.watchdog_interval_s = int(usec) / 2e6 if enabled else None

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *states: str) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto("\n".join(states).encode(), self._addr)
        except OSError:
            pass  # systemd gone or socket full: never let it stop the sensor

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
