"""The telemetry log: every MAVLink packet sent and received, as MAVProxy writes it.

Each record is an 8-byte big-endian microsecond Unix-epoch timestamp followed by the raw
packet, so ``mavlogdump.py`` reads the file, also while it is written and after a crash
(the buffer is flushed at least every ``FLUSH_S``, so a SIGKILL loses at most that).

Rotation: when ``name.tlog`` would grow past ``max_bytes`` it becomes ``name.1.tlog``, the
older parts shift up (``name.1.tlog`` -> ``name.2.tlog`` ...), and the highest-numbered
(oldest) parts are deleted while the parts plus a full current file would exceed
``max_total_bytes``. A ``name.tlog`` left by an earlier run is rotated away at start.
Any OSError (directory unwritable, disk full) logs one error and disables the tlog; it never
raises into the caller.
"""

from __future__ import annotations

import logging
import struct
import time
from pathlib import Path

log = logging.getLogger("mavlink_bridge")

FLUSH_S = 0.5
_STAMP = struct.Struct(">Q")


class TlogWriter:
    def __init__(self, path: str | Path, max_bytes: int, max_total_bytes: int) -> None:
        self.path = Path(path)
        self.max_bytes = max_bytes
        self.max_total_bytes = max_total_bytes
        self.enabled = True
        self.error = ""
        self.records = 0
        self.rotations = 0
        self._file = None
        self._size = 0
        self._last_flush = time.monotonic()
        self._guard(self._open)

    def part(self, i: int) -> Path:
        """Path of rotated part ``i`` (1 = newest)."""
        return self.path.with_name(f"{self.path.stem}.{i}{self.path.suffix}")

    def write(self, packet: bytes, unix_time: float | None = None) -> None:
        if not self.enabled:
            return
        stamp = int((time.time() if unix_time is None else unix_time) * 1e6)
        record = _STAMP.pack(stamp) + bytes(packet)
        self._guard(self._write, record)

    def maybe_flush(self) -> None:
        if self.enabled and time.monotonic() - self._last_flush >= FLUSH_S:
            self._guard(self._flush)

    def close(self) -> None:
        if self._file is not None:
            self._guard(self._flush)
            try:
                self._file.close()
            except OSError:
                pass
            self._file = None

    def state(self) -> dict:
        return {
            "enabled": self.enabled, "path": str(self.path), "bytes": self._size,
            "records": self.records, "rotations": self.rotations, "error": self.error,
        }

    def _guard(self, fn, *args) -> None:
        try:
            fn(*args)
        except OSError as e:
            self.enabled = False
            self.error = str(e)
            log.error("tlog %s disabled: %s (the MAVLink link keeps running)", self.path, e)
            if self._file is not None:
                try:
                    self._file.close()
                except OSError:
                    pass
                self._file = None

    def _open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self.path.stat().st_size > 0:
            self._rotate_parts()
        self._file = open(self.path, "ab")  # noqa: SIM115 - held open for the run
        self._size = self._file.tell()

    def _write(self, record: bytes) -> None:
        if self._size > 0 and self._size + len(record) > self.max_bytes:
            self._flush()
            self._file.close()
            self._file = None
            self._rotate_parts()
            self.rotations += 1
            self._file = open(self.path, "ab")  # noqa: SIM115
            self._size = 0
        self._file.write(record)
        self._size += len(record)
        self.records += 1
        if time.monotonic() - self._last_flush >= FLUSH_S:
            self._flush()

    def _flush(self) -> None:
        self._file.flush()
        self._last_flush = time.monotonic()

    def _rotate_parts(self) -> None:
        n = 0
        while self.part(n + 1).exists():
            n += 1
        for i in range(n, 0, -1):
            self.part(i).replace(self.part(i + 1))
        self.path.replace(self.part(1))
        sizes = [self.part(i).stat().st_size for i in range(1, n + 2)]
        while sizes and sum(sizes) + self.max_bytes > self.max_total_bytes:
            self.part(len(sizes)).unlink()
            sizes.pop()
