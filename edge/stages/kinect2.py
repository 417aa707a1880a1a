"""Source 'kinect2': a Kinect v2 (Kinect One) through libfreenect2 (extra 'kinect').

Colour is registered to the 512x424 depth grid by libfreenect2's Registration; depth is
converted mm -> m. The Kinect v2 has no IMU: gravity comes from the mounting attitude in
the config (the paper's camera sat on a pole, so it is fixed). Live: the graph feeds it
with the 'latest' policy.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from ..frame import Frame
from ..stage import StageContext


@dataclass
class Kinect2Config:
    #: device serial; empty = the first connected Kinect v2
    serial: str = ""
    #: libfreenect2 depth decoder: cpu | opengl | opencl | cuda (as built)
    pipeline: str = "cpu"
    #: mounting attitude: pitch > 0 looks up, roll > 0 lowers the camera's right side
    mount_pitch_deg: float = 0.0
    mount_roll_deg: float = 0.0
    #: gravity in the camera frame (x right, y down, z forward); overrides the mounting angles
    gravity: list[float] | None = None
    #: depth outside this range becomes NaN (Kinect v2: 0.5 .. 4.5 m specified, ~8 m usable)
    min_depth_m: float = 0.5
    max_depth_m: float = 8.0
    #: no frame for this long means the Kinect is gone: the source fails with a clear error
    frame_timeout_s: float = 3.0
    source_id: str = "kinect2"

    def validate(self) -> None:
        if self.pipeline not in ("cpu", "opengl", "opencl", "cuda"):
            raise ValueError(f"pipeline: expected cpu, opengl, opencl or cuda, got {self.pipeline!r}")
        if self.gravity is not None and (len(self.gravity) != 3 or sum(v * v for v in self.gravity) < 1e-12):
            raise ValueError(f"gravity: expected a non-zero [x, y, z], got {self.gravity}")
        if not 0 <= self.min_depth_m < self.max_depth_m:
            raise ValueError(f"min_depth_m: need 0 <= min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}")
        if self.frame_timeout_s <= 0:
            raise ValueError(f"frame_timeout_s: must be > 0, got {self.frame_timeout_s}")


class Kinect2Source:
    ROLE = "source"
    Config = Kinect2Config
    WRITES = ("rgb", "depth", "gravity", "camera_height")
    live = True

    def __init__(self, config: Kinect2Config) -> None:
        self.cfg = config
        self.device = None
        self._closing = threading.Event()

    def open(self, ctx: StageContext) -> None:
        import numpy as np

        from ..cameras.clock import DeviceClock
        from ..cameras.gravity import gravity_from_mounting
        from ..cameras.kinect2_convert import intrinsics_from_ir_params
        from ..cameras.kinect2_device import TICK_NS, WRAP_TICKS, Kinect2Device, import_freenect2

        self.ctx = ctx
        fn = import_freenect2()
        self.device = Kinect2Device(fn, self.cfg.serial, self.cfg.pipeline)
        self.intrinsics = intrinsics_from_ir_params(self.device.ir_params)
        c = self.cfg
        g = np.asarray(c.gravity, dtype=np.float64) if c.gravity is not None else gravity_from_mounting(c.mount_pitch_deg, c.mount_roll_deg)
        self.gravity_vec = g / np.linalg.norm(g)
        self.clock = DeviceClock(TICK_NS, WRAP_TICKS)
        self._seq = 0
        ctx.log.info("kinect2: streaming from %s (%s decoder)", self.device.serial, c.pipeline)

    def read(self) -> Frame | None:
        from ..cameras.kinect2_convert import frame_from_registration

        if self._closing.is_set() or self.device is None:
            return None
        got = self.device.wait(self.cfg.frame_timeout_s)
        if got is None:
            if self._closing.is_set():
                return None
            raise TimeoutError(f"kinect2: no frame from {self.device.serial} for {self.cfg.frame_timeout_s:.1f} s "
                               f"(unplugged or USB bandwidth exhausted?)")
        depth_mm, bgrx, ticks = got
        now = time.monotonic_ns()
        t_capture = self.clock.to_host(ticks, now)
        frame = frame_from_registration(depth_mm, bgrx, self.intrinsics, seq=self._seq, source_id=self.cfg.source_id,
                                        t_capture_ns=t_capture, t_wall_ns=time.time_ns() - (now - t_capture),
                                        gravity=self.gravity_vec, min_depth_m=self.cfg.min_depth_m,
                                        max_depth_m=self.cfg.max_depth_m)
        self._seq += 1
        return frame

    def close(self) -> None:
        self._closing.set()
        dev, self.device = self.device, None
        if dev is not None:
            dev.close()
            self.ctx.log.info("kinect2: device stopped and closed")
