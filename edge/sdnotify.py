"""systemd notification (Type=notify): READY once frames flow, WATCHDOG only while they do.

Speaks the sd_notify datagram protocol directly (no libsystemd binding needed). Outside
systemd (no NOTIFY_SOCKET) every call is a no-op. The watchdog is pinged only when the
sinks consumed new frames since the last ping, so a graph that stalls stops pinging and
systemd restarts the service (WatchdogSec= in the unit).
"""
from __future__ import annotations

import os
import socket
import time


class SystemdNotifier:
    def __init__(self, environ: dict | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "")
        if addr.startswith("@"):
            addr = "\0" + addr[1:]  # abstract namespace
        self.addr = addr or None
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        ok_pid = pid is None or pid == str(os.getpid())
        self.watchdog_s = int(usec) / 1e6 if (usec and usec.isdigit() and ok_pid) else None
        self.ready = False
        self._last_ping = 0.0
        self._last_frames = 0
        self._sock = None
        if self.addr:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, message: str) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto(message.encode(), self.addr)
        except OSError:
            pass  # systemd gone (shutdown): nothing useful to do

    def on_tick(self, metrics) -> None:
        if self._sock is None:
            return
        frames = min((m.frames for m in metrics.stages.values() if m.kind == "sink"), default=metrics.frames_out)
        if not self.ready and frames >= 1:
            self.ready = True
            self.notify("READY=1\nSTATUS=frames flowing")
        if self.watchdog_s and frames > self._last_frames:
            now = time.monotonic()
            if now - self._last_ping >= self.watchdog_s / 3:
                self.notify(f"WATCHDOG=1\nSTATUS={frames} frames")
                self._last_ping = now
                self._last_frames = frames

    def stopping(self) -> None:
        self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
