"""The gap a reconnect leaves in a camera's stream (the wait itself is edge.backoff)."""
from __future__ import annotations


def missed_frames(gap_ns: int, fps: float) -> int:
    """Frames a camera at ``fps`` would have delivered strictly inside a gap of ``gap_ns``."""
    if fps <= 0 or gap_ns <= 0:
        return 0
    return max(0, round(gap_ns * fps / 1e9) - 1)
