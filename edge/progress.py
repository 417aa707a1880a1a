"""Progress on stderr: the bars of long jobs (sim generate, hha over a folder, training, evaluation)
and the live status line of a running graph.

On a terminal a line is redrawn in place. Elsewhere (a log file, a pipe) a bar writes a plain line
every few seconds instead, so a log keeps a readable trace and no carriage-return smear.
"""
from __future__ import annotations

import sys
import time
from typing import Iterable, Iterator, TextIO, TypeVar

T = TypeVar("T")

#: clears the terminal line before it is drawn again (a shorter line would leave the old tail)
_REDRAW = "\r\x1b[K"


def format_duration(s: float) -> str:
    """Seconds as MM:SS, or H:MM:SS from an hour on."""
    s = int(max(s, 0))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


def is_terminal(stream: TextIO) -> bool:
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())


class LiveLine:
    """One line of text redrawn in place on a terminal; ``end()`` moves past it."""

    def __init__(self, stream: TextIO | None = None, enabled: bool = True) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.shown = False

    def show(self, text: str) -> None:
        if not self.enabled:
            return
        self.stream.write(_REDRAW + text)
        self.stream.flush()
        self.shown = True

    def clear(self) -> None:
        """Erase the line (what a bar that should not stay behind does when it is done)."""
        if self.shown:
            self.stream.write(_REDRAW)
            self.stream.flush()
            self.shown = False

    def end(self) -> None:
        """Keep the line and go on below it."""
        if self.shown:
            self.stream.write("\n")
            self.stream.flush()
            self.shown = False


class Progress:
    """n of ``total`` done, with a bar, the rate and the time left; ``total`` None counts without a bar.

    ``initial`` is work already done before this run (a resumed job): it fills the bar but not the rate.
    ``leave`` False erases the bar when it is closed (a per-epoch bar under a longer job).
    ``enabled`` False draws nothing at all.
    """

    def __init__(self, total: int | None, *, label: str = "", unit: str = "frames", initial: int = 0,
                 enabled: bool = True, stream: TextIO | None = None, width: int = 30,
                 min_interval_s: float = 0.5, plain_interval_s: float = 5.0, leave: bool = True) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.total = None if total is None else max(int(total), 0)
        self.n = self.start_n = initial
        self.label, self.unit, self.width, self.leave = label, unit, width, leave
        self.enabled = enabled
        self.tty = is_terminal(self.stream)
        self.min_interval = min_interval_s if self.tty else plain_interval_s
        self.postfix = ""
        self._line = LiveLine(self.stream, enabled and self.tty)
        self.t0 = time.monotonic()
        self.last = 0.0
        self._draw(force=True)

    def text(self) -> str:
        el = time.monotonic() - self.t0
        rate = (self.n - self.start_n) / el if el > 0 else 0.0
        parts = [self.label] if self.label else []
        if self.total is None:
            parts.append(f"{self.n} {self.unit}")
        else:
            frac = self.n / self.total if self.total else 1.0
            fill = min(self.width, int(round(frac * self.width)))
            parts += [f"[{'#' * fill}{'.' * (self.width - fill)}]", f"{self.n}/{self.total}", f"{100 * frac:5.1f}%"]
        parts.append(f"{rate:5.1f} {self.unit}/s elapsed {format_duration(el)}")
        if self.total is not None:
            eta = (self.total - self.n) / rate if rate > 0 else None
            parts.append(f"ETA {format_duration(eta) if eta is not None else '--:--'}")
        if self.postfix:
            parts.append(self.postfix)
        return " ".join(parts)

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self.last < self.min_interval:
            return
        self.last = now
        if self.tty:
            self._line.show(self.text())
        else:
            self.stream.write(self.text() + "\n")
            self.stream.flush()

    def update(self, k: int = 1) -> None:
        self.n += k
        self._draw()

    def set_postfix(self, **fields: object) -> None:
        """Figures shown after the bar (e.g. loss=0.412), drawn with the next update."""
        self.postfix = ", ".join(f"{k}={v}" for k, v in fields.items())

    def close(self) -> None:
        """The final state: kept as the last line (erased with ``leave`` False); draws nothing more after."""
        if not self.enabled:
            return
        if self.tty:
            if self.leave:
                self._line.show(self.text())
                self._line.end()
            else:
                self._line.clear()
        elif self.leave:
            self.stream.write(self.text() + "\n")
            self.stream.flush()
        self.enabled = False


def track(items: Iterable[T], *, total: int | None = None, **bar_options) -> Iterator[T]:
    """The items of ``items`` with a Progress bar counting them (``total`` defaults to ``len(items)``
    where it has one); the bar is closed when the loop ends or is left."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    bar = Progress(total, **bar_options)
    try:
        for item in items:
            yield item
            bar.update(1)
    finally:
        bar.close()
