"""Running `companion run` in another process, with a real NOTIFY_SOCKET and a peer."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"


class NotifySocket:
    """A datagram socket playing systemd's side of sd_notify."""

    def __init__(self, tmp: Path) -> None:
        self.path = str(tmp / "notify.sock")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.setblocking(False)
        self.received: list[tuple[float, str]] = []

    def drain(self) -> list[tuple[float, str]]:
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return self.received
            now = time.monotonic()
            self.received.extend((now, s) for s in data.decode().split("\n"))

    def states(self, prefix: str) -> list[float]:
        return [t for t, s in self.drain() if s.startswith(prefix)]

    def close(self) -> None:
        self.sock.close()


def with_speed_estimate(config: str) -> str:
    """The tests check VISION_SPEED_ESTIMATE too, which is off by default."""
    if "send_speed_estimate" in config:
        return config
    if "[mavlink]" in config:
        return config.replace("[mavlink]\n", "[mavlink]\nsend_speed_estimate = true\n", 1)
    return config + "\n[mavlink]\nsend_speed_estimate = true\n"


def with_simulated_allowed(config: str) -> str:
    """The test peers are no simulators (no SIM_STATE): let the synthetic scene feed
    them unless the test is about that refusal."""
    if "allow_simulated_on_real" in config:
        return config
    if "[service]" in config:
        return config.replace("[service]\n", "[service]\nallow_simulated_on_real = true\n", 1)
    return config + "\n[service]\nallow_simulated_on_real = true\n"


class ServiceProcess:
    """`python -m companion run ...` with stderr captured to a file (VISION_SPEED_ESTIMATE
    turned on unless the config says otherwise)."""

    def __init__(self, tmp: Path, *args: str, env: dict[str, str] | None = None,
                 config: str | None = None, name: str = "service") -> None:
        self.stderr_path = tmp / f"{name}.stderr"
        cmd = [sys.executable, "-m", "companion", "run", *args]
        if "--config" not in args:
            cfg = tmp / f"{name}.toml"
            cfg.write_text(with_simulated_allowed(with_speed_estimate(config or "")))
            cmd += ["--config", str(cfg)]
        full_env = {**os.environ, **(env or {})}
        self._err = open(self.stderr_path, "w")  # noqa: SIM115
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self._err,
                                     env=full_env)
        self.started = time.monotonic()

    @property
    def stderr(self) -> str:
        return self.stderr_path.read_text()

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> tuple[int, float]:
        """Send ``sig``; (exit code, seconds until it exited)."""
        t0 = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait(5)
        self._err.close()
        return code, time.monotonic() - t0


def mavlogdump(path: Path, types: str | None = None) -> list[str]:
    cmd = [sys.executable, str(MAVLOGDUMP)]
    if types:
        cmd += ["--types", types]
    out = subprocess.run([*cmd, str(path)], capture_output=True, text=True, timeout=120,
                         check=True).stdout
    return [line for line in out.splitlines() if ": " in line]


def tlog_records(path: Path) -> int:
    """Number of well-formed tlog records (timestamp + one MAVLink 2 packet) in a file."""
    data = path.read_bytes()
    i = n = 0
    while i + 8 + 12 <= len(data):
        if data[i + 8] != 0xFD:
            break
        length = data[i + 9]
        signed = data[i + 10] & 0x01
        size = 8 + 12 + length + (13 if signed else 0)
        if i + size > len(data):
            break
        i += size
        n += 1
    return n
