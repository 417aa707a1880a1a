"""Pacing a replay like a camera: each frame is released when its recorded time has passed.

One home for the rule every replaying source follows: the first frame sets the clock; a frame is
due at (its stamp - the first stamp) / speed after it; a jump longer than ``max_gap_s`` or a step
back in time (a clock jump, a paused capture) restarts the clock one frame period after the last
due time and is counted as ``timestamp_gaps``; a new pass over a looped recording restarts it one
frame period after the last due time too (or now, if the pass fell behind), so the wrap is paced
like every other frame (a camera never delivers two frames at once); a stop request ends the wait
at once. The frame period is the mean step between the stamps seen so far (``GAP_PERIOD_S``
before there are any).
"""
from __future__ import annotations

import threading
import time
from typing import Callable

#: the frame period before a recorded step is seen (a camera's 30 Hz)
GAP_PERIOD_S = 1 / 30


class ReplayPacer:
    """``stop``: the source's stop event; setting it ends a wait at once."""

    def __init__(self, speed: float, max_gap_s: float, count: Callable[[str, int], None],
                 stop: threading.Event) -> None:
        self.speed = float(speed)
        self.max_gap_s = float(max_gap_s)
        self.count = count
        self._stop = stop
        self._t0_rec: int | None = None
        self._t0_host = 0
        self._last_rec = 0
        self._last_due: int | None = None
        self._new_pass = False
        # recorded steps within a pass (ns) and their count: the recording's frame period
        self._steps_ns = 0
        self._steps = 0

    def restart(self) -> None:
        """The next frame starts a new pass over the recording: it is due one frame period after
        the last due time, whatever its stamp."""
        self._new_pass = self._last_due is not None

    def period_ns(self) -> int:
        """The frame period on the host's clock: the recording's mean step / speed."""
        if self._steps:
            return int(self._steps_ns / self._steps / self.speed)
        return int(GAP_PERIOD_S * 1e9)

    def wait(self, t_rec_ns: int) -> None:
        """Sleep until the frame stamped ``t_rec_ns`` is due (returns at once once stopped)."""
        if self._last_due is None:
            self._t0_rec, self._t0_host = t_rec_ns, time.monotonic_ns()
        elif self._new_pass:
            # a pass that fell behind (slow decoding) starts the next one now, not with a burst
            self._t0_rec, self._t0_host = t_rec_ns, max(self._last_due + self.period_ns(), time.monotonic_ns())
        else:
            step = (t_rec_ns - self._last_rec) / self.speed / 1e9
            if step > self.max_gap_s or step < 0:
                self.count("timestamp_gaps", 1)
                self._t0_rec, self._t0_host = t_rec_ns, self._last_due + self.period_ns()
            else:
                self._steps_ns += t_rec_ns - self._last_rec
                self._steps += 1
        self._new_pass = False
        self._last_rec = t_rec_ns
        due = self._t0_host + (t_rec_ns - self._t0_rec) / self.speed
        self._last_due = int(due)
        delay = (due - time.monotonic_ns()) / 1e9
        if delay > 0:
            self._stop.wait(delay)
