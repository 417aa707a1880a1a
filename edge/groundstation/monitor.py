"""Per-stream receive statistics over a sliding window; time is passed in (seconds)."""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np


@dataclass
class StreamStats:
    window_s: float = 2.0
    #: count seq gaps (for streams sent every frame; overlay and stats skip frames by design)
    every_frame: bool = True
    received: int = 0
    errors: int = 0
    last_seq: int | None = None
    seq_gaps: int = 0
    #: times seq went backwards: the publisher restarted
    seq_resets: int = 0
    #: when the last sample arrived (None: none yet)
    last_s: float | None = None
    _times: deque = field(default_factory=deque)
    _latency_ms: deque = field(default_factory=lambda: deque(maxlen=300))

    def add(self, now_s: float, seq: int, latency_ms: float) -> None:
        self.received += 1
        if self.last_seq is not None and seq < self.last_seq:
            self.seq_resets += 1
        elif self.every_frame and self.last_seq is not None and seq > self.last_seq + 1:
            self.seq_gaps += seq - self.last_seq - 1
        self.last_seq = seq
        self.last_s = now_s
        self._times.append(now_s)
        self._latency_ms.append(latency_ms)
        self._trim(now_s)

    def _trim(self, now_s: float) -> None:
        while self._times and now_s - self._times[0] > self.window_s:
            self._times.popleft()

    def rate_hz(self, now_s: float) -> float:
        self._trim(now_s)
        if len(self._times) < 2:
            return 0.0
        span = max(now_s - self._times[0], self._times[-1] - self._times[0])
        return (len(self._times) - 1) / span if span > 0 else 0.0

    def latency_ms(self, q: float) -> float | None:
        return float(np.percentile(list(self._latency_ms), q)) if self._latency_ms else None

    def summary(self, now_s: float) -> dict:
        return {"received": self.received, "rate_hz": self.rate_hz(now_s), "last_seq": self.last_seq,
                "seq_gaps": self.seq_gaps, "seq_resets": self.seq_resets, "errors": self.errors,
                "latency_p50_ms": self.latency_ms(50), "latency_p99_ms": self.latency_ms(99),
                "silent_s": None if self.last_s is None else now_s - self.last_s}


def format_line(stream: str, s: dict) -> str:
    lat = "-" if s["latency_p50_ms"] is None else f"{s['latency_p50_ms']:.1f}/{s['latency_p99_ms']:.1f}"
    return (f"{stream:<13} {s['rate_hz']:6.1f} Hz  latency p50/p99 {lat:>11} ms  "
            f"received {s['received']}  gaps {s['seq_gaps']}  errors {s['errors']}")


#: no sample on any stream for this long: the edge is offline. Labels come with every frame, so an
#: edge slower than one frame in this time reads offline between its frames; shorter than 2 s so
#: that a page polling a few times a second shows a lost edge within 2 s.
OFFLINE_AFTER_S = 1.5


def edge_state(streams: dict[str, dict], waited_s: float) -> str | None:
    """A line when the edge is not publishing: never heard from, or silent for OFFLINE_AFTER_S."""
    silent = [s["silent_s"] for s in streams.values() if s.get("silent_s") is not None]
    if not silent:
        return f"no publisher yet ({waited_s:.0f} s)" if waited_s >= OFFLINE_AFTER_S else None
    if min(silent) >= OFFLINE_AFTER_S:
        return f"edge offline: no sample for {min(silent):.0f} s"
    return None


def format_fractions(fractions: dict[str, float] | None) -> str:
    if not fractions:
        return "classes       -"
    return "classes       " + "  ".join(f"{k} {100 * v:.1f}%" for k, v in fractions.items())
