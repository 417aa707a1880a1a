"""depthai messages -> Frame: pure functions on real depthai objects (no device, no pipeline).

The functions only call methods of the messages and the CalibrationHandler they are given;
depthai itself is imported only where an enum is needed, inside the function.
"""
from __future__ import annotations

from typing import Any, Iterable

import cv2
import numpy as np

from ..frame import Frame, Intrinsics
from .clock import timedelta_ns
from .units import depth_mm_to_m


def _socket(socket: Any):
    if socket is not None and not isinstance(socket, str):
        return socket
    import depthai as dai

    return getattr(dai.CameraBoardSocket, socket or "CAM_A")


def intrinsics_from_calibration(calib: Any, width: int, height: int, socket: Any = None) -> Intrinsics:
    """Pinhole intrinsics of the colour camera at the output size (the aligned depth grid).

    depthai scales its factory calibration to the requested size and crops to keep the
    aspect ratio, as the Camera node does with its default resize mode (crop).
    """
    k = np.asarray(calib.getCameraIntrinsics(_socket(socket), int(width), int(height), keepAspectRatio=True), dtype=np.float64)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"oakd calibration: no usable intrinsics for {socket or 'CAM_A'} at {width}x{height}: {k.tolist()}")
    return Intrinsics(fx=float(k[0, 0]), fy=float(k[1, 1]), cx=float(k[0, 2]), cy=float(k[1, 2]), width=int(width), height=int(height))


def imu_rotation_from_calibration(calib: Any, socket: Any = None) -> np.ndarray | None:
    """3x3 rotation IMU frame -> camera frame from the device's calibration, or None if absent."""
    try:
        t = np.asarray(calib.getImuToCameraExtrinsics(_socket(socket), False), dtype=np.float64)
    except RuntimeError:  # "IMU calibration data is not available on device yet."
        return None
    if t.shape != (4, 4):
        return None
    r = t[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-3):
        return None
    return r


def rgb_from_imgframe(msg: Any) -> np.ndarray:
    """uint8 HxWx3 RGB from any colour ImgFrame (getCvFrame() always yields BGR or grey)."""
    img = msg.getCvFrame()
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.dtype != np.uint8 or img.shape[2] != 3:
        raise ValueError(f"oakd rgb: expected an 8-bit colour ImgFrame, got {msg.getType()} as {img.dtype} {img.shape}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def depth_from_imgframe(msg: Any, min_m: float = 0.0, max_m: float = float("inf")) -> np.ndarray:
    """float32 metres (NaN = no depth) from a RAW16 millimetre depth ImgFrame."""
    import depthai as dai

    if msg.getType() != dai.ImgFrame.Type.RAW16:
        raise ValueError(f"oakd depth: expected a RAW16 (uint16 mm) ImgFrame, got {msg.getType()}")
    mm = np.asarray(msg.getFrame())
    if mm.dtype != np.uint16:
        mm = mm.view(np.uint16).reshape(msg.getHeight(), msg.getWidth())
    return depth_mm_to_m(mm, min_m, max_m)


def accel_samples(imu_messages: Iterable[Any]) -> list[tuple[int, np.ndarray]]:
    """(host-synced time ns, accelerometer xyz m/s^2 in the IMU frame) of every packet, in order."""
    out = []
    for msg in imu_messages:
        msg_t = timedelta_ns(msg.getTimestamp())
        for p in msg.packets:
            a = p.acceleroMeter
            t = timedelta_ns(a.getTimestamp()) or msg_t
            out.append((t, np.array([a.x, a.y, a.z], dtype=np.float64)))
    out.sort(key=lambda s: s[0])
    return out


def frame_from_messages(rgb_msg: Any, depth_msg: Any, intrinsics: Intrinsics, *, seq: int, source_id: str,
                        t_capture_ns: int, t_wall_ns: int, gravity: np.ndarray | None = None,
                        min_depth_m: float = 0.0, max_depth_m: float = float("inf")) -> Frame:
    """One synced colour + aligned depth pair -> Frame on the depth grid (= intrinsics' size).

    A colour image of another size (a different output size was requested) is resampled
    to the depth grid, which the intrinsics describe.
    """
    depth = depth_from_imgframe(depth_msg, min_depth_m, max_depth_m)
    if depth.shape != intrinsics.shape:
        raise ValueError(f"oakd depth: {depth.shape[1]}x{depth.shape[0]} does not match the intrinsics' "
                         f"{intrinsics.width}x{intrinsics.height}")
    rgb = rgb_from_imgframe(rgb_msg)
    if rgb.shape[:2] != depth.shape:
        rgb = cv2.resize(rgb, (intrinsics.width, intrinsics.height), interpolation=cv2.INTER_AREA)
    return Frame.create(seq=seq, source_id=source_id, intrinsics=intrinsics, rgb=rgb, depth=depth,
                        t_capture_ns=t_capture_ns, t_wall_ns=t_wall_ns, gravity=gravity)
