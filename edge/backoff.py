"""Retry pacing for anything that reconnects: exponential backoff with a ceiling, reset after a success.

Cameras (oakd), the source supervisor (edge.supervise) and the MAVLink endpoint all wait this way
between attempts, so a device that stays away is polled a few times a second at first and then
every ``maximum_s``, never in a busy loop.
"""
from __future__ import annotations

import random


class Backoff:
    """Delays ``initial_s``, then each one ``factor`` times the last, capped at ``maximum_s``; reset() after
    a success starts again at ``initial_s``.

    The first delay is ``initial_s`` as given, even above the cap, so a caller that asks for a long
    first wait gets it. ``jitter`` (0 to <1) shortens each delay by a random fraction up to ``jitter``,
    so that several clients that lost the same peer do not retry in step; the sequence under it is
    unchanged and the cap still holds.
    """

    def __init__(self, initial_s: float = 0.5, maximum_s: float = 5.0, factor: float = 2.0, *,
                 jitter: float = 0.0, rng: random.Random | None = None) -> None:
        if not (initial_s > 0 and maximum_s > 0 and factor >= 1):
            raise ValueError(f"backoff: need initial ({initial_s}) > 0, maximum ({maximum_s}) > 0 "
                             f"and factor >= 1 ({factor})")
        if not 0 <= jitter < 1:
            raise ValueError(f"backoff: jitter: expected 0 <= jitter < 1, got {jitter}")
        self.initial_s, self.maximum_s, self.factor, self.jitter = initial_s, maximum_s, factor, jitter
        self._rng = rng if rng is not None else random.Random()
        self.reset()

    def reset(self) -> None:
        """After a success: the next delay is ``initial_s`` again and the attempt count starts over."""
        self._next = self.initial_s
        self.attempts = 0

    def next_delay(self) -> float:
        """The wait before the next attempt (seconds); counts the attempt."""
        d = self._next
        self._next = min(self._next * self.factor, self.maximum_s)
        self.attempts += 1
        if self.jitter:
            d *= 1.0 - self.jitter * self._rng.random()
        return d
