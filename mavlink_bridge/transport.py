"""Byte transports behind pymavlink-style connection strings.

``udpout:HOST:PORT`` (we send first; a connected UDP socket, so a vanished peer shows up as
ECONNREFUSED — reported through ``unreachable`` while sending goes on, since a UDP
"connection" has nothing to reopen and the datagrams may still reach a peer that listens),
``udpin:HOST:PORT`` / ``udp:HOST:PORT`` (bind, answer the last sender),
``tcp:HOST:PORT`` (client), and serial ``DEVICE[,BAUD]`` (pyserial, default 115200 baud).

Own transports rather than mavutil's: mavutil swallows send errors and writes to serial
ports without a timeout, so it could neither detect a lost link nor bound a write.
A transport raises :class:`LinkError` when the link is lost; a write that merely could not
go out now (full buffer, serial write timeout, no peer yet) returns False.
"""

from __future__ import annotations

import socket

import serial

UDP_MAX = 65535


class LinkError(Exception):
    """The link is lost; the caller closes the transport and reconnects."""


def _host_port(rest: str, conn: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"MAVLink connection {conn!r}: expected HOST:PORT")
    return host or "0.0.0.0", int(port)


class _Socket:
    """The socket transports' shared half: select() on the socket, close it."""

    sock: socket.socket

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()


class UdpOut(_Socket):
    datagram = True

    def __init__(self, host: str, port: int) -> None:
        self.unreachable = False  # the last ICMP said nobody listens on the peer's port
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            self.sock.connect((host, port))
        except OSError as e:
            self.sock.close()
            raise LinkError(f"udpout {host}:{port}: {e}") from e

    def read(self) -> list[bytes]:
        out = []
        while True:
            try:
                out.append(self.sock.recv(UDP_MAX))
                self.unreachable = False
            except BlockingIOError:
                return out
            except ConnectionRefusedError:  # ICMP port unreachable for an earlier datagram
                self.unreachable = True
                return out
            except OSError as e:
                raise LinkError(f"udpout receive: {e}") from e

    def write(self, buf: bytes) -> bool:
        for _ in range(2):  # a refused send only reports an earlier datagram's ICMP: retry
            try:
                self.sock.send(buf)
                return True
            except BlockingIOError:
                return False
            except ConnectionRefusedError:
                self.unreachable = True
            except OSError as e:
                raise LinkError(f"udpout send: {e}") from e
        return False


class UdpIn(_Socket):
    datagram = True

    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.setblocking(False)
        try:
            self.sock.bind((host, port))
        except OSError as e:
            self.sock.close()
            raise LinkError(f"udpin {host}:{port}: {e}") from e
        self.peer: tuple[str, int] | None = None

    def read(self) -> list[bytes]:
        out = []
        while True:
            try:
                data, self.peer = self.sock.recvfrom(UDP_MAX)
                out.append(data)
            except BlockingIOError:
                return out
            except ConnectionRefusedError:
                continue  # a stale ICMP error from an earlier peer; nothing to read
            except OSError as e:
                raise LinkError(f"udpin receive: {e}") from e

    def write(self, buf: bytes) -> bool:
        if self.peer is None:
            return False
        try:
            self.sock.sendto(buf, self.peer)
            return True
        except (BlockingIOError, ConnectionRefusedError):
            return False
        except OSError as e:
            raise LinkError(f"udpin send: {e}") from e


class TcpClient(_Socket):
    datagram = False

    def __init__(self, host: str, port: int, write_timeout: float) -> None:
        try:
            self.sock = socket.create_connection((host, port), timeout=0.5)
        except OSError as e:
            raise LinkError(f"tcp {host}:{port}: {e}") from e
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(write_timeout)  # bounds sendall; reads follow select()

    def read(self) -> list[bytes]:
        try:
            data = self.sock.recv(UDP_MAX, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return []
        except OSError as e:
            raise LinkError(f"tcp receive: {e}") from e
        if not data:
            raise LinkError("tcp: connection closed by the peer")
        return [data]

    def write(self, buf: bytes) -> bool:
        try:
            self.sock.sendall(buf)
            return True
        except TimeoutError:
            return False
        except OSError as e:
            raise LinkError(f"tcp send: {e}") from e


class SerialPort:
    datagram = False

    def __init__(self, device: str, baud: int, write_timeout: float) -> None:
        try:
            self.port = serial.Serial(
                device, baud, timeout=0, write_timeout=write_timeout, exclusive=True
            )
        except (serial.SerialException, OSError, ValueError) as e:
            raise LinkError(f"serial {device}: {e}") from e

    def fileno(self) -> int:
        return self.port.fileno()

    def read(self) -> list[bytes]:
        try:
            data = self.port.read(max(1, self.port.in_waiting))
        except (serial.SerialException, OSError) as e:
            raise LinkError(f"serial receive: {e}") from e
        return [data] if data else []

    def write(self, buf: bytes) -> bool:
        try:
            self.port.write(buf)
            return True
        except serial.SerialTimeoutException:
            return False
        except (serial.SerialException, OSError) as e:
            raise LinkError(f"serial send: {e}") from e

    def close(self) -> None:
        self.port.close()


Transport = UdpOut | UdpIn | TcpClient | SerialPort


def check_connection(conn: str) -> None:
    """Raise ValueError if ``conn`` is not a connection string we understand."""
    for prefix in ("udpout:", "udpin:", "udp:", "tcp:"):
        if conn.startswith(prefix):
            _host_port(conn[len(prefix):], conn)
            return
    device, _, baud = conn.partition(",")
    if not device or (baud and not baud.isdigit()):
        raise ValueError(f"MAVLink connection {conn!r}: expected udpout:/udpin:/tcp:HOST:PORT "
                         "or DEVICE[,BAUD]")


def open_transport(conn: str, write_timeout: float) -> Transport:
    """Open the transport named by ``conn``; :class:`LinkError` if it cannot be opened now."""
    check_connection(conn)
    if conn.startswith("udpout:"):
        return UdpOut(*_host_port(conn[7:], conn))
    if conn.startswith("udpin:"):
        return UdpIn(*_host_port(conn[6:], conn))
    if conn.startswith("udp:"):
        return UdpIn(*_host_port(conn[4:], conn))
    if conn.startswith("tcp:"):
        return TcpClient(*_host_port(conn[4:], conn), write_timeout)
    device, _, baud = conn.partition(",")
    return SerialPort(device, int(baud or 115200), write_timeout)

