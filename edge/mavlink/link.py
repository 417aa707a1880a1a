"""A MAVLink 2 endpoint that never blocks its caller for long and counts what fails.

pymavlink parses the connection string and encodes (and signs) the messages, but its
own write() swallows socket errors, so a dead peer would go unnoticed. Here the encoder
writes through ``_StrictWriter``, which raises, so every failed send is counted, the
connection is dropped and re-opened with a growing back-off (up to ``retry_max_s``).

Blocking bounds: TCP sockets and serial ports get a write timeout (``write_timeout_s``);
UDP never blocks. Connecting to a TCP peer tries once per attempt.

UDP is connectionless: sending to a port nobody listens on raises nothing on Linux, so
a lost UDP peer shows up only at the receiver. ``udpin:`` sends to the peers it has
heard from (a GCS or MAVProxy that sends its heartbeat first).
"""
from __future__ import annotations

import os
import select
import socket
import threading
import time
from typing import Any, Callable

from ..backoff import Backoff

#: connection string prefixes we accept; anything else must be a serial device path
NETWORK_PREFIXES = ("udpout:", "udpin:", "udp:", "tcp:", "tcpin:")


class NoPeer(Exception):
    """udpin: nobody has talked to us yet, so there is no one to send to."""


def check_url(url: str) -> None:
    """Syntax of a pymavlink connection string, checked without opening anything."""
    if url.startswith(NETWORK_PREFIXES):
        parts = url.split(":")
        if len(parts) != 3 or not parts[1] or not parts[2].isdigit() or not 0 < int(parts[2]) < 65536:
            raise ValueError(f"url: expected {parts[0]}:HOST:PORT, got {url!r}")
    elif not url.startswith("/"):
        raise ValueError(f"url: expected udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT "
                         f"or a serial device path such as /dev/ttyAMA0, got {url!r}")


class _StrictWriter:
    """What the pymavlink encoder writes to: the raw socket or port, errors raised."""

    def __init__(self, conn: Any) -> None:
        from pymavlink import mavutil

        self.conn = conn
        if isinstance(conn, mavutil.mavudp):
            self.kind = "udpin" if conn.udp_server else "udpout"
        elif isinstance(conn, mavutil.mavtcp):
            self.kind = "tcp"
        elif isinstance(conn, mavutil.mavserial):
            self.kind = "serial"
        else:
            self.kind = "other"

    def write(self, buf: bytes) -> None:
        c = self.conn
        if self.kind == "udpout":
            c.port.sendto(buf, c.destination_addr)
        elif self.kind == "udpin":
            if not c.clients:
                raise NoPeer()
            for addr in list(c.clients):
                c.port.sendto(buf, addr)
        elif self.kind == "tcp":
            c.port.sendall(buf)
        elif self.kind == "serial":
            n = c.port.write(buf)
            if n is not None and n != len(buf):
                raise OSError(f"serial write: {n} of {len(buf)} bytes written")
        else:
            c.write(buf)


class Endpoint:
    """One MAVLink connection, shared by the sink's threads (every call takes the lock)."""

    def __init__(self, url: str, *, baud: int = 921600, system_id: int = 1, component_id: int = 196,
                 key: bytes | None = None, count: Callable[[str, int], None] = lambda k, n=1: None,
                 log=None, retry_min_s: float = 0.25, retry_max_s: float = 5.0, write_timeout_s: float = 0.2) -> None:
        check_url(url)
        self.url, self.baud = url, baud
        self.system_id, self.component_id = system_id, component_id
        self._key = key
        self.count = count
        self.log = log
        self.write_timeout_s = write_timeout_s
        self._lock = threading.Lock()
        self._conn: Any = None
        self._next_try = 0.0
        self._backoff = Backoff(retry_min_s, retry_max_s)
        self.connected_once = False
        self.sent: dict[str, int] = {}

    @property
    def signing(self) -> bool:
        return self._key is not None

    # -- connection ------------------------------------------------------------------
    def _open(self) -> Any:
        os.environ["MAVLINK20"] = "1"  # must be set before pymavlink picks its dialect
        from pymavlink import mavutil

        conn = mavutil.mavlink_connection(
            self.url, baud=self.baud, source_system=self.system_id, source_component=self.component_id,
            dialect="ardupilotmega", autoreconnect=False, retries=0, input=True,
        )
        writer = _StrictWriter(conn)
        if writer.kind == "tcp":
            conn.port.settimeout(self.write_timeout_s)
        elif writer.kind == "serial":
            conn.port.write_timeout = self.write_timeout_s
        conn.mav.file = writer
        if self._key is not None:
            conn.setup_signing(self._key, sign_outgoing=True)
        return conn

    def _ensure(self) -> Any:
        if self._conn is not None:
            return self._conn
        now = time.monotonic()
        if now < self._next_try:
            return None
        try:
            self._conn = self._open()
        except Exception as exc:  # noqa: BLE001 - any failure to open is a connect error, retried
            self.count("connect_errors", 1)
            self._schedule_retry(f"cannot open {self.url}: {type(exc).__name__}: {exc}")
            return None
        if self.connected_once:
            self.count("reconnects", 1)
            if self.log:
                self.log.info("mavlink: reconnected to %s", self.url)
        self.connected_once = True
        self._backoff.reset()
        return self._conn

    def _schedule_retry(self, why: str) -> None:
        delay = self._backoff.next_delay()
        if self.log:
            self.log.warning("mavlink: %s; retrying in %.2f s", why, delay)
        self._next_try = time.monotonic() + delay

    def _drop(self, why: str) -> None:
        self.count("link_lost", 1)
        conn, self._conn = self._conn, None
        try:
            conn.close()
        except Exception:  # noqa: BLE001
            pass
        self._schedule_retry(why)

    def connect(self) -> bool:
        with self._lock:
            return self._ensure() is not None

    # -- traffic ---------------------------------------------------------------------
    def send(self, name: str, build: Callable[[Any], Any]) -> bool:
        """Encode ``build(conn.mav)`` and send it; False (and counted) if it did not go out."""
        with self._lock:
            conn = self._ensure()
            if conn is None:
                self.count("not_connected", 1)
                return False
            try:
                conn.mav.send(build(conn.mav))
            except NoPeer:
                self.count("no_peer", 1)
                return False
            except OSError as exc:
                self.count("send_errors", 1)
                self._drop(f"send to {self.url} failed: {type(exc).__name__}: {exc}")
                return False
            self.sent[name] = self.sent.get(name, 0) + 1
            return True

    def poll(self, max_messages: int = 50) -> int:
        """Read what peers sent (udpin learns its peers this way); never waits."""
        with self._lock:
            conn = self._conn
            if conn is None:
                return 0
            n = 0
            try:
                while n < max_messages and self._readable(conn):
                    if conn.recv_msg() is None:
                        break
                    n += 1
            except (OSError, ValueError) as exc:
                self.count("recv_errors", 1)
                self._drop(f"receive from {self.url} failed: {type(exc).__name__}: {exc}")
            return n

    @staticmethod
    def _readable(conn: Any) -> bool:
        port = conn.port
        if hasattr(port, "in_waiting"):
            return port.in_waiting > 0
        r, _, _ = select.select([port], [], [], 0)
        if r and port.type == socket.SOCK_STREAM and port.recv(1, socket.MSG_PEEK) == b"":
            raise ConnectionResetError("the peer closed the connection")
        return bool(r)

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                try:
                    self._conn.close()
                except Exception:  # noqa: BLE001
                    pass
                self._conn = None
