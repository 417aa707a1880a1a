"""Device timestamps -> host monotonic time (the clock of Frame.t_capture_ns).

A camera stamps frames with its own free-running counter. The host sees each frame some
transfer delay later. The offset host - device is estimated as the smallest
``host_receive - device_time`` seen so far (the least-delayed frame is the best witness
of the true offset), allowed to creep up slowly so that clock drift cannot pin it to a
stale value; a device clock that jumps back (a device restart) starts a new estimate.
"""
from __future__ import annotations

from datetime import timedelta

#: how fast the offset estimate may grow: 200 ppm of elapsed device time
DRIFT_ALLOWANCE = 2e-4


def timedelta_ns(td: timedelta) -> int:
    """Exact integer nanoseconds of a timedelta (float seconds would lose ns)."""
    return (td.days * 86_400 + td.seconds) * 1_000_000_000 + td.microseconds * 1_000


class DeviceClock:
    """Maps device ticks to host monotonic ns.

    ``tick_ns``: length of one device tick (libfreenect2: 100_000, i.e. 0.1 ms).
    ``wrap_ticks``: counter modulus (2**32 for a uint32 counter) or None.
    """

    def __init__(self, tick_ns: int = 1, wrap_ticks: int | None = None) -> None:
        if tick_ns <= 0:
            raise ValueError(f"tick_ns: must be > 0, got {tick_ns}")
        self.tick_ns = int(tick_ns)
        self.wrap_ticks = wrap_ticks
        self.reset()

    def reset(self) -> None:
        self._last_ticks: int | None = None
        self._wraps = 0
        self._offset: int | None = None
        self._last_device_ns = 0
        self.resets = 0

    def _unwrap(self, ticks: int) -> int | None:
        """Unwrapped ticks, or None when the counter jumped back (device restarted)."""
        last = self._last_ticks
        if last is not None and ticks < last:
            if self.wrap_ticks and last - ticks > self.wrap_ticks // 2:
                self._wraps += 1
            else:
                return None
        self._last_ticks = ticks
        return ticks + self._wraps * (self.wrap_ticks or 0)

    def to_host(self, device_ticks: int, host_receive_ns: int) -> int:
        """Host monotonic ns at which the device stamped ``device_ticks``; never after receipt."""
        unwrapped = self._unwrap(int(device_ticks))
        if unwrapped is None:
            self.reset()
            self.resets += 1
            unwrapped = self._unwrap(int(device_ticks))
        device_ns = unwrapped * self.tick_ns
        candidate = host_receive_ns - device_ns
        if self._offset is None:
            self._offset = candidate
        else:
            elapsed = max(0, device_ns - self._last_device_ns)
            self._offset = min(candidate, self._offset + int(elapsed * DRIFT_ALLOWANCE))
        self._last_device_ns = device_ns
        return min(device_ns + self._offset, host_receive_ns)


def synced_capture_ns(stamp_ns: int, host_receive_ns: int, max_age_ns: int = 5_000_000_000) -> int | None:
    """A stamp already on the host monotonic clock (depthai's getTimestamp()), if plausible.

    depthai keeps device time synced to the host steady clock, which on Linux is
    CLOCK_MONOTONIC, the clock of time.monotonic_ns(). A stamp in the future or older
    than ``max_age_ns`` is not on this clock (a replayed or unsynced message): None.
    """
    age = host_receive_ns - stamp_ns
    if 0 <= age <= max_age_ns:
        return int(stamp_ns)
    return None
