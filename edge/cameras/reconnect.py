"""Reconnect pacing: exponential backoff with a ceiling, and the gap it leaves in a stream."""
from __future__ import annotations


class Backoff:
    """Delays initial, initial*factor, ... capped at maximum; reset() after a success."""

    def __init__(self, initial_s: float = 0.5, maximum_s: float = 5.0, factor: float = 2.0) -> None:
        if initial_s <= 0 or maximum_s < initial_s or factor < 1:
            raise ValueError(f"backoff: need 0 < initial ({initial_s}) <= maximum ({maximum_s}) and factor >= 1 ({factor})")
        self.initial_s, self.maximum_s, self.factor = initial_s, maximum_s, factor
        self.reset()

    def reset(self) -> None:
        self._next = self.initial_s
        self.attempts = 0

    def next_delay(self) -> float:
        d = self._next
        self._next = min(self._next * self.factor, self.maximum_s)
        self.attempts += 1
        return d


def missed_frames(gap_ns: int, fps: float) -> int:
    """Frames a camera at ``fps`` would have delivered strictly inside a gap of ``gap_ns``."""
    if fps <= 0 or gap_ns <= 0:
        return 0
    return max(0, round(gap_ns * fps / 1e9) - 1)
