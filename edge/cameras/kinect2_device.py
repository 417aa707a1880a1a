"""pylibfreenect2 plumbing for the Kinect v2: optional import, device, registration.

pylibfreenect2 is a Cython wrapper that only builds against an installed libfreenect2
(no wheel, no Debian package ships it): see deploy/build-libfreenect2.sh.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from .kinect2_convert import HEIGHT, WIDTH

INSTALL_HELP = (
    "the Kinect v2 needs libfreenect2 built from source and the pylibfreenect2 wrapper: "
    "run `sudo deploy/build-libfreenect2.sh` (installs libfreenect2 into /usr/local), then "
    "`LIBFREENECT2_INSTALL_PREFIX=/usr/local pip install -e '.[kinect]'`; "
    "a USB 3 host controller is required"
)
#: libfreenect2 Frame.timestamp ticks are 0.1 ms, in a uint32 counter
TICK_NS = 100_000
WRAP_TICKS = 2**32
POLL_S = 0.002


class Kinect2Unavailable(RuntimeError):
    """pylibfreenect2 (or libfreenect2 under it) is not installed."""


class NoKinectError(RuntimeError):
    """No Kinect v2 is connected (or not the one asked for)."""


def import_freenect2():
    try:
        import pylibfreenect2
    except ImportError as exc:
        raise Kinect2Unavailable(f"kinect2: pylibfreenect2 is not available ({exc}); {INSTALL_HELP}") from None
    return pylibfreenect2


def list_serials(fn: Any) -> list[str]:
    ctx = fn.Freenect2()
    return [_text(ctx.getDeviceSerialNumber(i)) for i in range(ctx.enumerateDevices())]


def _text(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _packet_pipeline(fn: Any, name: str):
    classes = {"cpu": "CpuPacketPipeline", "opengl": "OpenGLPacketPipeline", "opencl": "OpenCLPacketPipeline",
               "cuda": "CudaPacketPipeline"}
    cls = getattr(fn, classes[name], None)
    if cls is None:
        raise Kinect2Unavailable(f"kinect2.pipeline: {name!r} is not in this pylibfreenect2 build "
                                 f"(libfreenect2 was built without it); use pipeline = \"cpu\"")
    return cls()


class Kinect2Device:
    """An opened, streaming Kinect v2 that hands out registered 512x424 pairs."""

    def __init__(self, fn: Any, serial: str = "", pipeline: str = "cpu") -> None:
        self.fn = fn
        self.context = fn.Freenect2()
        n = self.context.enumerateDevices()
        serials = [_text(self.context.getDeviceSerialNumber(i)) for i in range(n)]
        if not serials:
            raise NoKinectError("kinect2: no Kinect v2 found (libfreenect2 enumerated 0 devices). Plug it into a "
                                "USB 3 port with its power adapter, and check with `arborseg probe`")
        if serial and serial not in serials:
            raise NoKinectError(f"kinect2: no Kinect v2 with serial {serial!r}; connected: {', '.join(serials)}")
        self.serial = serial or serials[0]
        self.device = self.context.openDevice(self.serial, pipeline=_packet_pipeline(fn, pipeline))
        if self.device is None:
            raise NoKinectError(f"kinect2: could not open Kinect v2 {self.serial} (in use by another process?)")
        types = fn.FrameType.Color | fn.FrameType.Ir | fn.FrameType.Depth
        self.listener = fn.SyncMultiFrameListener(types)
        self.device.setColorFrameListener(self.listener)
        self.device.setIrAndDepthFrameListener(self.listener)
        self.device.start()
        # the factory parameters are read from the device when it starts
        self.ir_params = self.device.getIrCameraParams()
        self.registration = fn.Registration(self.ir_params, self.device.getColorCameraParams())
        self._undistorted = fn.Frame(WIDTH, HEIGHT, 4)
        self._registered = fn.Frame(WIDTH, HEIGHT, 4)
        self._stopped = False

    def wait(self, timeout_s: float) -> tuple[np.ndarray, np.ndarray, int] | None:
        """(undistorted depth mm float32, registered BGRX uint8, device ticks), or None on timeout.

        pylibfreenect2's waitForNewFrame() has no timeout, so it is only called once
        hasNewFrame() says a frame set is complete.
        """
        deadline = time.monotonic() + timeout_s
        while not self.listener.hasNewFrame():
            if self._stopped or time.monotonic() > deadline:
                return None
            time.sleep(POLL_S)
        frames = self.listener.waitForNewFrame()
        try:
            color, depth = frames["color"], frames["depth"]
            self.registration.apply(color, depth, self._undistorted, self._registered)
            d = np.array(self._undistorted.asarray(np.float32), dtype=np.float32, copy=True)
            c = np.array(self._registered.asarray(np.uint8), dtype=np.uint8, copy=True)
            ticks = int(depth.timestamp)
        finally:
            self.listener.release(frames)
        return d, c, ticks

    def close(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        try:
            self.device.stop()
        finally:
            self.device.close()
