"""Camera models and the paper's capture trajectory: a spiral around the tree, axis level.

Conventions as edge.frame: camera x right, y down, z forward; a pose is camera-to-world with
world z up; gravity is the world's down (0, 0, -1) in the camera frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.frame import Intrinsics

#: depth-camera pinholes by name, at their native size (0-based pixel centres)
CAMERAS: dict[str, Intrinsics] = {
    # Kinect v2 depth: 512x424, fx = fy ~ 365.5 (factory units 365.456), ideal principal point
    "kinect_v2": Intrinsics(fx=365.5, fy=365.5, cx=255.5, cy=211.5, width=512, height=424),
    # OAK-D stereo depth (OV9282 mono pair, ~72 deg HFOV) at 640x400
    "oakd": Intrinsics(fx=441.0, fy=441.0, cx=319.5, cy=199.5, width=640, height=400),
}


def camera_intrinsics(name: str = "kinect_v2", size: tuple[int, int] | None = None) -> Intrinsics:
    """A named camera, optionally resampled to ``size`` = (width, height) with the same field of view.

    ``name`` may also be ``"fx,fy,cx,cy"`` (0-based pixel centres) for any pinhole; ``size`` is then the
    image size those intrinsics belong to (required).
    """
    if "," in name:
        try:
            fx, fy, cx, cy = (float(v) for v in name.split(","))
        except ValueError:
            raise ValueError(f"camera: expected a preset ({', '.join(CAMERAS)}) or fx,fy,cx,cy, got {name!r}") from None
        if size is None:
            raise ValueError("camera: custom intrinsics fx,fy,cx,cy need --size WxH (the size they belong to)")
        return Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=int(size[0]), height=int(size[1]))
    if name not in CAMERAS:
        raise ValueError(f"camera: unknown {name!r}; available: {', '.join(CAMERAS)} (or fx,fy,cx,cy)")
    intr = CAMERAS[name]
    if size is not None and tuple(size) != intr.size:
        intr = intr.scaled(*size)
    return intr


def look_at_level(position: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """Camera-to-world pose at ``position`` looking horizontally at the vertical line through ``target_xy``."""
    p = np.asarray(position, np.float64)
    fwd = np.array([target_xy[0] - p[0], target_xy[1] - p[1], 0.0])
    n = np.linalg.norm(fwd)
    fwd = fwd / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    down = np.array([0.0, 0.0, -1.0])
    right = np.cross(down, fwd)  # x = y cross z
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, fwd, p
    return pose


def gravity_in_camera(pose: np.ndarray) -> np.ndarray:
    """World down expressed in the camera frame (unit vector)."""
    return np.asarray(pose, np.float64)[:3, :3].T @ np.array([0.0, 0.0, -1.0])


@dataclass(frozen=True)
class Spiral:
    """The capture path: ``turns`` turns around the trunk while the distance sweeps between
    ``distance_min`` and ``distance_max`` ``sweeps`` times (out and back) and the height climbs
    from ``height_min`` to ``height_max`` (as a fraction of the tree's height when ``relative``)."""

    frames: int = 720
    turns: float = 6.0
    distance_min: float = 1.0
    distance_max: float = 8.0
    sweeps: float = 3.0
    height_min: float = 0.15
    height_max: float = 0.6
    relative_height: bool = True
    start_azimuth: float = 0.0

    def validate(self) -> None:
        if self.frames < 1:
            raise ValueError(f"frames: must be >= 1, got {self.frames}")
        if not 0 < self.distance_min <= self.distance_max:
            raise ValueError(f"distance: expected 0 < min <= max, got {self.distance_min}, {self.distance_max}")
        if self.height_min > self.height_max or self.height_min < 0:
            raise ValueError(f"height: expected 0 <= min <= max, got {self.height_min}, {self.height_max}")

    def poses(self, tree_height: float = 1.0, center_xy=(0.0, 0.0)) -> np.ndarray:
        """(frames, 4, 4) camera-to-world poses."""
        self.validate()
        n = self.frames
        s = np.arange(n) / max(n - 1, 1)
        az = self.start_azimuth + 2 * math.pi * self.turns * s
        # triangle wave: uniform coverage of the distance range, out and back
        tri = np.abs(((s * self.sweeps * 2) % 2) - 1.0)
        dist = self.distance_max + (self.distance_min - self.distance_max) * tri
        k = tree_height if self.relative_height else 1.0
        h = (self.height_min + (self.height_max - self.height_min) * s) * k
        cx, cy = center_xy
        out = np.empty((n, 4, 4))
        for i in range(n):
            pos = np.array([cx + dist[i] * math.cos(az[i]), cy + dist[i] * math.sin(az[i]), max(h[i], 0.05)])
            out[i] = look_at_level(pos, (cx, cy))
        return out
