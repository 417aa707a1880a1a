"""Source 'oakd': a Luxonis OAK-D (depthai 3): colour + aligned stereo depth + IMU gravity.

Live by default (the graph feeds it with the 'latest' policy). With ``replay = DIR`` it
plays a session recorded with ``record_mcap = DIR`` through depthai's own ReplayMessage
nodes, no device needed, paced by depthai at the recorded rate; the graph behind a replay is
lossless (the 'block' policy). Pairs that depthai's host queue let go before this source read
them (it keeps the newest, live or replayed) are counted (skipped_frames).

The device is probed with getAllAvailableDevices() before anything is opened, so a
missing camera fails in about a second with a clear message instead of depthai's 11 s
search. After an unplug the source waits for the device with exponential backoff,
reopens it and carries on; the gap is counted (reconnects, gap_ms, gap_frames).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..frame import Frame
from ..stage import StageContext


@dataclass
class OakdConfig:
    #: device id (MXID) or name/IP; empty = the first available device
    device_id: str = ""
    #: colour output size (the frame grid; depth is aligned to it)
    width: int = 640
    height: int = 400
    fps: float = 15.0
    #: accelerometer rate for the gravity estimate
    imu_rate_hz: int = 100
    #: low-pass time constant of the gravity estimate, seconds
    gravity_tau_s: float = 0.5
    #: gravity in the camera frame when the device has no IMU (or no IMU calibration for the rotation)
    fallback_gravity: list[float] | None = None
    subpixel: bool = True
    lr_check: bool = True
    extended_disparity: bool = False
    #: depth outside this range becomes NaN (no measurement)
    min_depth_m: float = 0.2
    max_depth_m: float = 15.0
    #: no frame for this long means the device is gone
    frame_timeout_s: float = 2.0
    #: wait for an unplugged device to come back (false: fail at once)
    reconnect: bool = True
    #: give up after this long without a device (0 = keep trying)
    reconnect_timeout_s: float = 60.0
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 5.0
    #: replay a recorded OAK session (MCAP directory) instead of opening a device
    replay: str = ""
    #: also record the raw device streams (MCAP) and calibration into this directory
    record_mcap: str = ""
    source_id: str = "oakd"

    def validate(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError(f"width: frame must be at least 8x8, got {self.width}x{self.height}")
        if not 0 < self.fps <= 120:
            raise ValueError(f"fps: expected 0 < fps <= 120, got {self.fps}")
        if self.imu_rate_hz <= 0:
            raise ValueError(f"imu_rate_hz: must be > 0, got {self.imu_rate_hz}")
        if self.gravity_tau_s < 0:
            raise ValueError(f"gravity_tau_s: must be >= 0, got {self.gravity_tau_s}")
        if self.fallback_gravity is not None and len(self.fallback_gravity) != 3:
            raise ValueError(f"fallback_gravity: expected [x, y, z], got {self.fallback_gravity}")
        if not 0 <= self.min_depth_m < self.max_depth_m:
            raise ValueError(f"min_depth_m: need 0 <= min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}")
        if self.frame_timeout_s <= 0:
            raise ValueError(f"frame_timeout_s: must be > 0, got {self.frame_timeout_s}")
        if not 0 < self.backoff_initial_s <= self.backoff_max_s:
            raise ValueError(f"backoff_initial_s: need 0 < backoff_initial_s <= backoff_max_s, got "
                             f"{self.backoff_initial_s}, {self.backoff_max_s}")
        if self.replay and self.record_mcap:
            raise ValueError("record_mcap: cannot record MCAP while replaying (use `arborseg record` to keep frames)")


#: how long the first frame after (re)opening waits for the first IMU sample
IMU_FIRST_WAIT_S = 0.5


class OakdSource:
    ROLE = "source"
    Config = OakdConfig
    WRITES = ("rgb", "depth", "gravity")
    #: reconnects with its own backoff after an unplug; the graph does not wrap it again
    reconnects_itself = True

    def __init__(self, config: OakdConfig, backend=None) -> None:
        self.cfg = config
        self.live = not config.replay
        #: where devices come from; tests put a host-only stand-in here (the USB boundary)
        self.backend = backend
        self._streams = None
        self._closing = threading.Event()
        self._lock = threading.Lock()

    # -- lifecycle -----------------------------------------------------------------
    def open(self, ctx: StageContext) -> None:
        from ..cameras import oakd_device as dev
        from ..backoff import Backoff

        self.ctx = ctx
        self._seq = 0
        self._last_capture_ns: int | None = None
        self._gap_started_ns: int | None = None
        self._backoff = Backoff(self.cfg.backoff_initial_s, self.cfg.backoff_max_s)
        if self.cfg.replay:
            self._set_streams(dev.build_replay_pipeline(self.cfg.replay))
            return
        if self.backend is None:
            self.backend = dev.UsbBackend()
        info = self.backend.find(self.cfg.device_id)
        if info is None:
            raise dev.NoDeviceError(dev.no_device_message(self.cfg.device_id))
        self._set_streams(self.backend.open(info, self.cfg))

    def _set_streams(self, streams) -> None:
        from ..cameras.gravity import GravityFilter
        from ..cameras.oakd_convert import imu_rotation_from_calibration, intrinsics_from_calibration

        meta = streams.meta
        w, h = int(meta.get("width", self.cfg.width)), int(meta.get("height", self.cfg.height))
        self.fps = float(meta.get("fps", self.cfg.fps))
        self.intrinsics = intrinsics_from_calibration(streams.calibration, w, h, meta.get("socket"))
        rotation = imu_rotation_from_calibration(streams.calibration, meta.get("socket"))
        if rotation is None and meta.get("has_imu", True):
            self.ctx.log.warning("oakd: the device calibration has no IMU extrinsics; gravity uses the IMU axes as camera axes")
            self.ctx.count("imu_uncalibrated", 1)
        self.gravity = GravityFilter(self.cfg.gravity_tau_s, rotation)
        self.mono_to_wall_ns = meta.get("mono_to_wall_ns")
        self._device_seq: int | None = None  # each (re)opened pipeline numbers its frames afresh
        with self._lock:
            self._streams = streams
        self.ctx.log.info("oakd: streaming %dx%d at %.0f fps (%s)", w, h, self.fps, streams.platform)

    def interrupt(self) -> None:
        """The graph is stopping: leave a frame wait or a reconnect loop now."""
        self._closing.set()

    def close(self) -> None:
        self._closing.set()
        with self._lock:
            streams, self._streams = self._streams, None
        if streams is not None:
            streams.close()
            self.ctx.log.info("oakd: pipeline stopped, device closed")

    # -- frames --------------------------------------------------------------------
    def read(self) -> Frame | None:
        from ..cameras.oakd_device import DeviceLost

        while not self._closing.is_set():
            streams = self._streams
            if streams is None:
                if not self._reconnect():
                    return None
                continue
            try:
                pair = streams.next_group(self.cfg.frame_timeout_s)
                if pair is None:
                    raise DeviceLost(f"oakd: no frame for {self.cfg.frame_timeout_s:.1f} s")
            except DeviceLost as exc:
                if self.cfg.replay or self._closing.is_set():
                    return None  # the end of a replay, or close() stopped the pipeline
                self._lost(streams, exc)
                continue
            return self._convert(streams, *pair)
        return None

    def _convert(self, streams, rgb_msg, depth_msg) -> Frame:
        from ..cameras.clock import synced_capture_ns, timedelta_ns
        from ..cameras.oakd_convert import accel_samples, frame_from_messages
        from ..cameras.reconnect import missed_frames

        # right after (re)opening, the first colour/depth pair can beat the first IMU batch
        # to the host: wait a little for it rather than hand out a frame without gravity
        first_wait = IMU_FIRST_WAIT_S if self.gravity.samples == 0 and streams.imu_queue is not None else 0.0
        for t, a in accel_samples(streams.imu_messages(first_wait)):
            self.gravity.update(a, t)
        now = time.monotonic_ns()
        stamp = timedelta_ns(depth_msg.getTimestamp())
        if self.cfg.replay:
            # a replay enters the graph now; its wall time is the recorded one
            t_capture = now
            t_wall = stamp + self.mono_to_wall_ns if self.mono_to_wall_ns is not None else time.time_ns()
        else:
            synced = synced_capture_ns(stamp, now)
            if synced is None:
                self.ctx.count("unsynced_timestamps", 1)
            t_capture = now if synced is None else synced
            t_wall = time.time_ns() - (now - t_capture)
        g = self.gravity.gravity
        if g is None and self.cfg.fallback_gravity is not None:
            g = self.cfg.fallback_gravity
        if self._gap_started_ns is not None:
            gap = t_capture - self._gap_started_ns
            self.ctx.count("gap_ms", int(gap / 1e6))
            self.ctx.count("gap_frames", missed_frames(gap, self.fps))
            self._gap_started_ns = None
        # depthai's host queue keeps the newest pairs when this thread falls behind (a replay's too:
        # its pace is the recording's), and the colour frames' numbers are what tell how many it let go
        device_seq = int(rgb_msg.getSequenceNum())
        if self._device_seq is not None and device_seq > self._device_seq + 1:
            self.ctx.count("skipped_frames", device_seq - self._device_seq - 1)
        self._device_seq = device_seq
        frame = frame_from_messages(rgb_msg, depth_msg, self.intrinsics, seq=self._seq, source_id=self.cfg.source_id,
                                    t_capture_ns=t_capture, t_wall_ns=t_wall, gravity=g,
                                    min_depth_m=self.cfg.min_depth_m, max_depth_m=self.cfg.max_depth_m)
        self._seq += 1
        self._last_capture_ns = t_capture
        return frame

    # -- unplug / replug -----------------------------------------------------------
    def _lost(self, streams, exc: Exception) -> None:
        self.ctx.log.warning("%s", exc)
        self.ctx.count("device_lost", 1)
        with self._lock:
            if self._streams is streams:
                self._streams = None
        streams.close()
        self._gap_started_ns = self._last_capture_ns if self._last_capture_ns is not None else time.monotonic_ns()
        if not self.cfg.reconnect:
            raise exc
        self._backoff.reset()
        self._lost_at = time.monotonic()

    def _reconnect(self) -> bool:
        """Wait (with backoff) for the device and reopen it; False if close() interrupted."""
        from ..cameras.oakd_device import NoDeviceError

        limit = self.cfg.reconnect_timeout_s
        while not self._closing.is_set():
            info = self.backend.find(self.cfg.device_id)
            if info is not None:
                try:
                    streams = self.backend.open(info, self.cfg)
                except Exception as exc:  # noqa: BLE001 - a half-enumerated device fails to open; try again
                    self.ctx.log.warning("oakd: reopening failed: %s", exc)
                else:
                    if self._closing.is_set():
                        streams.close()
                        return False
                    self._set_streams(streams)
                    self.ctx.count("reconnects", 1)
                    return True
            if limit > 0 and time.monotonic() - self._lost_at > limit:
                raise NoDeviceError(f"oakd: the device did not come back within {limit:.0f} s "
                                    f"(oakd.reconnect_timeout_s); {self._backoff.attempts} attempts")
            self._closing.wait(self._backoff.next_delay())
        return False


