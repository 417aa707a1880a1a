"""A small progress bar with rate and ETA on stderr (a plain line per update when not a TTY)."""
from __future__ import annotations

import sys
import time


def format_duration(s: float) -> str:
    s = int(max(s, 0))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


class Progress:
    def __init__(self, total: int, *, initial: int = 0, enabled: bool = True, stream=sys.stderr,
                 label: str = "", width: int = 30, min_interval_s: float = 0.5) -> None:
        self.total, self.n, self.start_n = max(total, 0), initial, initial
        self.enabled, self.stream, self.label, self.width = enabled, stream, label, width
        self.t0 = time.monotonic()
        self.last = 0.0
        self.min_interval = min_interval_s if stream.isatty() else 5.0
        self.tty = stream.isatty()
        self._draw(force=True)

    def text(self) -> str:
        frac = self.n / self.total if self.total else 1.0
        fill = int(round(frac * self.width))
        el = time.monotonic() - self.t0
        done_here = self.n - self.start_n
        rate = done_here / el if el > 0 else 0.0
        eta = (self.total - self.n) / rate if rate > 0 else float("nan")
        eta_s = format_duration(eta) if eta == eta else "--:--"
        return (f"{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {self.n}/{self.total} "
                f"{100 * frac:5.1f}% {rate:5.1f} frames/s elapsed {format_duration(el)} ETA {eta_s}")

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self.last < self.min_interval:
            return
        self.last = now
        end = "\r" if self.tty else "\n"
        self.stream.write(self.text() + end)
        self.stream.flush()

    def update(self, k: int = 1) -> None:
        self.n += k
        self._draw()

    def close(self) -> None:
        if self.enabled:
            self.stream.write(self.text() + "\n")
            self.stream.flush()
            self.enabled = False
