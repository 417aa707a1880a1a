"""Source 'synthetic': replays a generated (sim) recording with its ground truth, adding Kinect v2
noise on the fly.

Recordings from ``arborseg sim generate`` store clean depth; this source hands the graph what a
Kinect v2 would have measured (edge.depth.kinect_noise) and keeps the exact labels as
``gt_labels``, so a graph with a segmentation stage can report live accuracy. The noise of recorded
frame k depends only on (noise_seed, k), so a replay is the same every run, whatever the threading;
a looped replay repeats it on every pass (``repeat_noise``) and so pays for it once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..depth.kinect_noise import KinectNoiseConfig, incidence_cos, kinect_noise
from ..frame import Frame
from ..stage import StageContext
from .recorded import RecordedConfig, RecordedSource


#: memory for what is kept per recorded frame (64 MB: 300 frames at 256x212, 75 at 512x424)
KEEP_BYTES = 64 * 2**20


@dataclass
class SyntheticConfig:
    #: a recording written by `arborseg sim generate` (one tree)
    path: str = ""
    #: fast = as fast as the graph takes frames; realtime = paced by the recorded timestamps (30 Hz)
    rate: str = "fast"
    speed: float = 1.0
    #: rate = realtime: a timestamp jump longer than this (seconds) is cut to one frame period
    max_gap_s: float = 1.0
    loop: bool = False
    skip_bad: bool = False
    #: add the Kinect v2 noise model; false replays the clean depth
    noise: bool = True
    noise_seed: int = 0
    #: every pass of a looped replay brings the same noisy frames (drawn once per recorded frame and
    #: kept, up to 64 MB), as replaying one noisy capture would; false draws new noise on every pass
    repeat_noise: bool = True
    axial: bool = True
    lateral: bool = True
    edges: bool = True
    grazing: bool = True
    range_limits: bool = True
    max_range_m: float = 4.5
    min_range_m: float = 0.5

    def noise_config(self) -> KinectNoiseConfig:
        return KinectNoiseConfig(axial=self.axial, lateral=self.lateral, edges=self.edges, grazing=self.grazing,
                                 range_limits=self.range_limits, max_range_m=self.max_range_m,
                                 min_range_m=self.min_range_m)

    def validate(self) -> None:
        RecordedConfig(path=self.path, rate=self.rate, speed=self.speed, max_gap_s=self.max_gap_s).validate()
        self.noise_config().validate()


class SyntheticReplaySource:
    ROLE = "source"
    Config = SyntheticConfig
    WRITES = ("rgb", "depth", "gt_labels", "gravity", "camera_height", "pose")
    replay = True

    def __init__(self, config: SyntheticConfig) -> None:
        self.cfg = config
        self.live = config.rate == "realtime"
        self.inner = RecordedSource(RecordedConfig(path=config.path, format="arborseg", rate=config.rate,
                                                   speed=config.speed, loop=config.loop, skip_bad=config.skip_bad,
                                                   max_gap_s=config.max_gap_s))
        self.noise_cfg = config.noise_config()

    def open(self, ctx: StageContext) -> None:
        self.inner.open(ctx)
        self.ctx = ctx
        # per recorded frame: its noisy depth (repeat_noise), else its incidence angles, which depend
        # on the clean depth alone; computed once, not once per loop
        self._kept: dict[int, np.ndarray] = {}
        self._kept_bytes = 0
        if self.cfg.noise:
            np.random.default_rng(self.cfg.noise_seed)  # numpy imports its generators on first use: now, not on frame 1
        if "species" not in self.inner.reader.meta:
            ctx.log.warning("%s: not a sim recording (no 'species' in meta.json); replaying it anyway", self.cfg.path)

    def read(self) -> Frame | None:
        f = self.inner.read()
        if f is None:
            return None
        if f.gt_labels is None:
            self.ctx.count("frames_without_labels", 1)
        if not self.cfg.noise:
            return f
        noisy = self._noisy(f)
        return Frame.create(seq=f.seq, source_id=f.source_id, intrinsics=f.intrinsics, rgb=f.rgb, depth=noisy,
                            t_capture_ns=f.t_capture_ns, t_wall_ns=f.t_wall_ns, gravity=f.gravity,
                            camera_height=f.camera_height, pose=f.pose, gt_labels=f.gt_labels)

    def _noisy(self, f: Frame) -> np.ndarray:
        """Frame k's noise comes from (noise_seed, k): k the recorded index with repeat_noise, else
        the emitted seq (which keeps rising across loops)."""
        i = self.inner.index
        if self.cfg.repeat_noise:
            noisy = self._kept.get(i)
            if noisy is None:
                noisy = kinect_noise(f.depth, f.intrinsics, np.random.default_rng([self.cfg.noise_seed, i]),
                                     config=self.noise_cfg)
                noisy.setflags(write=False)
                self._keep(i, noisy)
            return noisy
        cos = None
        if self.noise_cfg.axial or self.noise_cfg.grazing:
            cos = self._kept.get(i)
            if cos is None:
                cos = incidence_cos(f.depth, f.intrinsics)
                self._keep(i, cos)
        return kinect_noise(f.depth, f.intrinsics, np.random.default_rng([self.cfg.noise_seed, f.seq]),
                            config=self.noise_cfg, cos_theta=cos)

    def _keep(self, i: int, arr: np.ndarray) -> None:
        if self._kept_bytes + arr.nbytes <= KEEP_BYTES:
            self._kept[i] = arr
            self._kept_bytes += arr.nbytes

    def interrupt(self) -> None:
        self.inner.interrupt()

    def close(self) -> None:
        self.inner.close()
        self._kept = {}
