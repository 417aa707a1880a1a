"""The `stats` stream: a 1 Hz JSON document about what the publisher saw and sent.

StatsWindow is fed one record per frame and emits a document once per period; time is
passed in (monotonic seconds), so it is tested without clocks or sessions.
"""
from __future__ import annotations

from collections import defaultdict

import numpy as np

from .schema import SCHEMA_VERSION


def _p(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


class StatsWindow:
    def __init__(self, period_s: float, model: str, classes: str) -> None:
        self.period_s = period_s
        self.model = model
        self.classes = classes
        self.frames_total = 0
        self.seq_gaps_total = 0
        self.counters: dict[str, int] = defaultdict(int)
        self._last_seq: int | None = None
        self._start: float | None = None
        self._docs = 0
        self._reset()

    def _reset(self) -> None:
        self._n = 0
        self._latency_ms: list[float] = []
        self._encode_ms: list[float] = []
        self._stage_ms: dict[str, list[float]] = defaultdict(list)
        self._fractions: dict[str, float] | None = None
        self._seq: int | None = None
        self._t_capture_ns = 0

    def add(self, now_s: float, seq: int, t_capture_wall_ns: int, latency_ms: float, encode_ms: float,
            marks: dict[str, tuple[int, int]], fractions: dict[str, float] | None) -> None:
        if self._start is None:
            self._start = now_s
        if self._last_seq is not None and seq > self._last_seq + 1:
            self.seq_gaps_total += seq - self._last_seq - 1
        self._last_seq = seq
        self.frames_total += 1
        self._n += 1
        self._seq = seq
        self._t_capture_ns = t_capture_wall_ns
        self._latency_ms.append(latency_ms)
        self._encode_ms.append(encode_ms)
        for stage, (a, b) in marks.items():
            self._stage_ms[stage].append((b - a) / 1e6)
        if fractions is not None:
            self._fractions = fractions

    def count(self, key: str, n: int = 1) -> None:
        self.counters[key] += n

    def pending(self) -> bool:
        """Frames were added since the last document."""
        return self._n > 0

    def due(self, now_s: float) -> bool:
        # The first document goes out with the first frame, so a ground station sees the
        # model and class table at once rather than a period later.
        return self._start is not None and (self._docs == 0 or now_s - self._start >= self.period_s)

    def emit(self, now_s: float) -> dict:
        """The document for the window that ends now; starts the next window."""
        elapsed = max(now_s - (self._start if self._start is not None else now_s), 1e-9)
        doc = {
            "schema": SCHEMA_VERSION,
            "seq": self._seq,
            "t_capture_ns": self._t_capture_ns,
            "window_s": elapsed,
            "fps": self._n / elapsed if elapsed >= 0.05 else None,
            "frames": self.frames_total,
            "latency_ms": {
                "capture_to_publish_p50": _p(self._latency_ms, 50),
                "capture_to_publish_p99": _p(self._latency_ms, 99),
                "encode_p50": _p(self._encode_ms, 50),
                "stages_p50": {k: _p(v, 50) for k, v in self._stage_ms.items()},
            },
            "drops": {"upstream_seq_gaps": self.seq_gaps_total, **dict(self.counters)},
            "class_fractions": self._fractions,
            "classes": self.classes,
            "model": self.model,
        }
        self._start = now_s
        self._docs += 1
        self._reset()
        return doc
