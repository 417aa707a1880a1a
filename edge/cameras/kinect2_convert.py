"""libfreenect2 registration output -> Frame: pure numpy.

libfreenect2's Registration gives, on the 512x424 depth grid, the undistorted depth
(float32 mm, 0 = none) and the colour registered to it (BGRX uint8, 0 where no colour
pixel maps). The undistorted depth keeps the IR camera's pinhole matrix.
"""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from ..frame import Frame, Intrinsics
from .units import depth_mm_to_m

WIDTH, HEIGHT = 512, 424


def intrinsics_from_ir_params(params: Any) -> Intrinsics:
    """Intrinsics of the 512x424 depth grid from libfreenect2's IrCameraParams (fx, fy, cx, cy)."""
    fx, fy, cx, cy = (float(getattr(params, k)) for k in ("fx", "fy", "cx", "cy"))
    if not (fx > 0 and fy > 0):
        raise ValueError(f"kinect2 IR camera parameters: fx, fy must be > 0, got fx={fx}, fy={fy}")
    return Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=WIDTH, height=HEIGHT)


def frame_from_registration(undistorted_mm: np.ndarray, registered_bgrx: np.ndarray, intrinsics: Intrinsics, *,
                            seq: int, source_id: str, t_capture_ns: int, t_wall_ns: int,
                            gravity: np.ndarray | None = None, min_depth_m: float = 0.0,
                            max_depth_m: float = float("inf")) -> Frame:
    """Registered colour (BGRX) + undistorted depth (mm) -> Frame with RGB and metres."""
    if undistorted_mm.shape != (HEIGHT, WIDTH) or undistorted_mm.dtype != np.float32:
        raise ValueError(f"kinect2 depth: expected float32 {HEIGHT}x{WIDTH} (HxW) mm, got "
                         f"{undistorted_mm.dtype} {undistorted_mm.shape}")
    if registered_bgrx.shape != (HEIGHT, WIDTH, 4) or registered_bgrx.dtype != np.uint8:
        raise ValueError(f"kinect2 registered colour: expected uint8 {HEIGHT}x{WIDTH}x4 BGRX, got "
                         f"{registered_bgrx.dtype} {registered_bgrx.shape}")
    depth = depth_mm_to_m(undistorted_mm, min_depth_m, max_depth_m)
    rgb = cv2.cvtColor(registered_bgrx, cv2.COLOR_BGRA2RGB)
    return Frame.create(seq=seq, source_id=source_id, intrinsics=intrinsics, rgb=rgb, depth=depth,
                        t_capture_ns=t_capture_ns, t_wall_ns=t_wall_ns, gravity=gravity)
