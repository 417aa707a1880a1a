"""Source 'scene': frames of the analytic test scene (edge.synthetic) along an orbit.

Deterministic: frame k depends only on k and the config. Not a live source, but it can
be paced to a frame rate to stand in for a camera in tests and benchmarks.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

from ..frame import Frame, Intrinsics
from ..stage import StageContext
from ..synthetic import camera_pose, gravity_in_camera, render


@dataclass
class SceneConfig:
    width: int = 256
    height: int = 212
    #: horizontal field of view in degrees (Kinect v2 depth: 70.6)
    hfov_deg: float = 70.6
    #: number of frames (0 = endless)
    frames: int = 60
    distance_min: float = 2.0
    distance_max: float = 5.0
    height_min: float = 1.2
    height_max: float = 2.5
    #: camera pitch in degrees (positive looks down, negative up)
    pitch_deg: float = 0.0
    #: frames per second to pace to (0 = as fast as possible)
    fps: float = 0.0
    #: behave as a live camera (the graph then uses the 'latest' edge policy)
    live: bool = False

    def validate(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError(f"width: frame must be at least 8x8, got {self.width}x{self.height}")
        if not 1 < self.hfov_deg < 170:
            raise ValueError(f"hfov_deg: expected 1..170, got {self.hfov_deg}")
        if self.width > 8192 or self.height > 8192:
            raise ValueError(f"width: frame must be at most 8192x8192, got {self.width}x{self.height}")
        if self.frames < 0:
            raise ValueError(f"frames: expected >= 0 (0 = endless), got {self.frames}")
        if not 0 <= self.fps <= 1000:
            raise ValueError(f"fps: expected 0..1000 (0 = as fast as possible), got {self.fps}")
        if not 0 < self.distance_min <= self.distance_max:
            raise ValueError(f"distance_min: expected 0 < distance_min <= distance_max, got "
                             f"{self.distance_min}, {self.distance_max}")


class AnalyticSceneSource:
    ROLE = "source"
    Config = SceneConfig
    WRITES = ("rgb", "depth", "gt_labels", "gravity", "camera_height", "pose")

    def __init__(self, config: SceneConfig) -> None:
        self.cfg = config
        self.live = config.live

    def open(self, ctx: StageContext) -> None:
        c = self.cfg
        f = (c.width / 2) / math.tan(math.radians(c.hfov_deg) / 2)
        self.intr = Intrinsics(f, f, (c.width - 1) / 2, (c.height - 1) / 2, c.width, c.height)
        self.k = 0
        self.t0 = time.monotonic()

    def pose(self, k: int):
        c = self.cfg
        n = max(c.frames, 60)
        s = (k % n) / n
        az = 2 * math.pi * s * 2  # two turns
        dist = c.distance_min + (c.distance_max - c.distance_min) * (0.5 - 0.5 * math.cos(2 * math.pi * s))
        h = c.height_min + (c.height_max - c.height_min) * s
        return camera_pose(dist, az, h, pitch=math.radians(c.pitch_deg))

    def read(self) -> Frame | None:
        c = self.cfg
        if c.frames and self.k >= c.frames:
            return None
        if c.fps > 0:
            due = self.t0 + self.k / c.fps
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        pose = self.pose(self.k)
        rgb, depth, labels = render(self.intr, pose)
        frame = Frame.create(
            seq=self.k, source_id="scene", intrinsics=self.intr, rgb=rgb, depth=depth,
            t_wall_ns=1_700_000_000_000_000_000 + int(self.k * 1e9 / 30),
            gravity=gravity_in_camera(pose), camera_height=float(pose[2, 3]), pose=pose, gt_labels=labels,
        )
        self.k += 1
        return frame

    def close(self) -> None:
        pass
