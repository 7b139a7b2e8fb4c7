"""One MAVLink 2 endpoint: transport, framing, signing, counters, tlog and reconnect.

Single-threaded by design: the bridge's I/O thread (or the setup-autopilot command) owns
it. Link loss (a transport error) closes the transport and schedules a reopen with a
doubling backoff (``reconnect_min_s`` .. ``reconnect_max_s``), reset when the peer is heard
again; the loss is logged once per outage, not per message. Malformed bytes never raise:
pymavlink's robust parser turns them into BAD_DATA, which is counted (``bad_bytes``,
``parse_errors``); on datagram transports a packet cut short at the end of a datagram is
counted and dropped, since a MAVLink packet never spans two datagrams.
"""

from __future__ import annotations

import logging
import select
import threading
import time
from collections import Counter

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mavlink_bridge.signing import reject_unsigned
from mavlink_bridge.tlog import TlogWriter
from mavlink_bridge.transport import LinkError, Transport, open_transport

log = logging.getLogger("mavlink_bridge")

_SIGNING_EPOCH = 1420070400  # 2015-01-01, the MAVLink signing timestamp's origin


def signing_timestamp() -> int:
    """MAVLink signing time now: 10 µs units since 2015-01-01."""
    return int(max(0.0, time.time() - _SIGNING_EPOCH) * 1e5)


class Link:
    def __init__(self, connection: str, *, source_system: int, source_component: int,
                 write_timeout_s: float = 0.05, reconnect_min_s: float = 0.1,
                 reconnect_max_s: float = 1.0, signing_key: bytes | None = None,
                 tlog: TlogWriter | None = None) -> None:
        self.connection = connection
        self.write_timeout_s = write_timeout_s
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.tlog = tlog
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.enable_signing(signing_key)
        self.transport: Transport | None = None
        self._next_attempt = 0.0
        self._backoff = reconnect_min_s
        self._outage_logged = False
        self._opened_once = False
        self.lock = threading.Lock()  # guards the counters for readers in other threads
        self.sent: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.counts: Counter[str] = Counter()  # bad_bytes, parse_errors, ...

    def enable_signing(self, key: bytes) -> None:
        """Sign everything sent from now on and refuse unsigned messages (counted as
        ``signature_rejected``)."""
        s = self.mav.signing
        s.secret_key = key
        s.sign_outgoing = True
        s.allow_unsigned_callback = reject_unsigned
        s.timestamp = signing_timestamp()

    @property
    def is_open(self) -> bool:
        return self.transport is not None

    def ensure_open(self, now: float) -> bool:
        """Open the transport if it is closed and the backoff has elapsed."""
        if self.transport is not None:
            return True
        if now < self._next_attempt:
            return False
        try:
            self.transport = open_transport(self.connection, self.write_timeout_s)
        except LinkError as e:
            self._schedule_retry(now, e)
            return False
        if self._opened_once:
            self._count("reconnects")
        self._opened_once = True
        return True

    def _schedule_retry(self, now: float, err: Exception) -> None:
        self._count("link_errors")
        if not self._outage_logged:
            log.warning("MAVLink link %s down: %s; reconnecting", self.connection, err)
            self._outage_logged = True
        else:
            log.debug("MAVLink link %s: %s", self.connection, err)
        self._next_attempt = now + self._backoff
        self._backoff = min(self.reconnect_max_s, self._backoff * 2.0)

    def _close_transport(self) -> None:
        if self.transport is not None:
            try:
                self.transport.close()
            except OSError:
                pass
            self.transport = None

    def _fail(self, err: LinkError) -> None:
        self._close_transport()
        self._schedule_retry(time.monotonic(), err)

    def _peer_alive(self) -> None:
        self._backoff = self.reconnect_min_s
        if self._outage_logged:
            log.info("MAVLink link %s up", self.connection)
            self._outage_logged = False

    def _count(self, key: str, n: int = 1) -> None:
        with self.lock:
            self.counts[key] += n

    def send(self, msg: mavlink2.MAVLink_message) -> bool:
        """Pack and write ``msg``; False if the link is down or the write was dropped."""
        if self.transport is None:
            return False
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        try:
            ok = self.transport.write(buf)
        except LinkError as e:
            self._fail(e)
            return False
        self._note_unreachable()
        if not ok:
            self._count("dropped_writes")
            return False
        with self.lock:
            self.sent[msg.get_type()] += 1
        if self.tlog is not None:
            self.tlog.write(buf)
        return True

    def receive(self) -> list[mavlink2.MAVLink_message]:
        """Read what is available and parse it; the valid messages."""
        if self.transport is None:
            return []
        try:
            chunks = self.transport.read()
        except LinkError as e:
            self._fail(e)
            return []
        self._note_unreachable()
        out = []
        for chunk in chunks:
            out.extend(self._parse(chunk))
            if self.transport.datagram:
                self._drop_partial()
        if out:
            self._peer_alive()
        return out

    def _note_unreachable(self) -> None:
        """A UDP peer that is not listening: logged once per outage, sending goes on."""
        if getattr(self.transport, "unreachable", False) and not self._outage_logged:
            self._count("link_errors")
            log.warning("MAVLink link %s down: nobody listens at the peer; still sending",
                        self.connection)
            self._outage_logged = True

    def _parse(self, chunk: bytes) -> list[mavlink2.MAVLink_message]:
        msgs = self.mav.parse_buffer(chunk) or []
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                if "signature" in str(m.reason):
                    self._count("signature_rejected")
                else:
                    self._count("parse_errors")
                    self._count("bad_bytes", len(m.data))
                continue
            good.append(m)
            with self.lock:
                self.received[m.get_type()] += 1
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())
        return good

    def _drop_partial(self) -> None:
        mav = self.mav
        left = mav.buf_len()
        if left > 0:
            self._count("parse_errors")
            self._count("bad_bytes", left)
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def wait(self, timeout: float, wake_fd: int | None = None) -> list[mavlink2.MAVLink_message]:
        """Wait up to ``timeout`` for input (or ``wake_fd``), then receive."""
        fds = [] if wake_fd is None else [wake_fd]
        if self.transport is not None:
            try:
                fds.append(self.transport.fileno())
            except (OSError, ValueError) as e:
                self._fail(LinkError(str(e)))
        elif self._next_attempt > 0:
            timeout = max(0.0, min(timeout, self._next_attempt - time.monotonic()))
        if not fds:
            time.sleep(timeout)
            return []
        try:
            readable, _, _ = select.select(fds, [], [], max(0.0, timeout))
        except (OSError, ValueError) as e:
            self._fail(LinkError(str(e)))
            return []
        if self.transport is not None and readable and readable != [wake_fd]:
            return self.receive()
        return []

    def snapshot(self) -> dict:
        with self.lock:
            return {"sent": dict(self.sent), "received": dict(self.received), **self.counts}

    def close(self) -> None:
        self._close_transport()
