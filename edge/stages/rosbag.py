"""Source 'rosbag': replays a ROS 2 bag's colour + depth images and CameraInfo (edge.recording.rosbag).

Topic names come from a camera preset (realsense, oak, zed) or are set one by one. A message
that cannot be decoded or converted is skipped and counted (bad_frames), a colour image without
a depth image within max_dt is counted (unpaired_frames); a bag without one good frame is an error.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

from ..frame import Frame
from ..pacing import ReplayPacer
from ..recording.codec import RecordingError
from ..stage import StageContext

PRESET_NAMES = ("realsense", "oak", "zed")


@dataclass
class RosbagConfig:
    #: the bag: a rosbag2 folder (metadata.yaml), or one .mcap, .db3 or ROS 1 .bag file
    path: str = ""
    #: default topic names of a camera driver: realsense | oak | zed (docs/foxglove.md)
    preset: str = "realsense"
    #: sensor_msgs/Image colour topic ("" = the preset's)
    rgb_topic: str = ""
    #: sensor_msgs/Image depth topic aligned to the colour camera ("" = the preset's)
    depth_topic: str = ""
    #: sensor_msgs/CameraInfo of the colour camera ("" = the preset's)
    info_topic: str = ""
    #: colour and depth pair when their header stamps are at most this many seconds apart
    max_dt: float = 0.02
    #: fast = as fast as the graph takes frames; realtime = paced by the header stamps
    rate: str = "fast"
    #: speed factor for rate = realtime
    speed: float = 1.0
    #: start again at the end
    loop: bool = False
    #: rate = realtime: a longer jump between two stamps (seconds) is cut to one frame period, counted
    max_gap_s: float = 1.0

    def validate(self) -> None:
        if not self.path:
            raise ValueError("path: a bag (rosbag2 folder or .mcap / .db3 file) is required")
        if self.preset not in PRESET_NAMES:
            raise ValueError(f"preset: expected one of {', '.join(PRESET_NAMES)}, got {self.preset!r}")
        for key in ("rgb_topic", "depth_topic", "info_topic"):
            v = getattr(self, key)
            if v and not v.startswith("/"):
                raise ValueError(f"{key}: expected an absolute topic name (/camera/...), got {v!r}")
        if not 0 < self.max_dt <= 1:
            raise ValueError(f"max_dt: expected (0, 1] seconds, got {self.max_dt}")
        if self.rate not in ("fast", "realtime"):
            raise ValueError(f"rate: expected 'fast' or 'realtime', got {self.rate!r}")
        if not 0 < self.speed <= 1000:
            raise ValueError(f"speed: expected (0, 1000], got {self.speed}")
        if not 0 < self.max_gap_s <= 3600:
            raise ValueError(f"max_gap_s: expected (0, 3600] seconds, got {self.max_gap_s}")

    def topics(self):
        from ..recording.rosbag import PRESETS, TopicSet

        p = PRESETS[self.preset]
        return TopicSet(self.rgb_topic or p.rgb, self.depth_topic or p.depth, self.info_topic or p.info)


class RosbagSource:
    """seq counts frames emitted; t_capture_ns is the host time the frame entered the graph;
    t_wall_ns is the colour image's header stamp."""

    ROLE = "source"
    Config = RosbagConfig
    WRITES = ("rgb", "depth")
    #: a replay's faults are errors to report, not a device to reopen
    replay = True

    def __init__(self, config: RosbagConfig) -> None:
        self.cfg = config
        self.reader = None
        self._frames = None
        self._stop = threading.Event()
        self.live = config.rate == "realtime"

    def open(self, ctx: StageContext) -> None:
        from ..recording.rosbag import RosbagReader

        self.ctx = ctx
        try:
            self.reader = RosbagReader(self.cfg.path, self.cfg.topics(), max_dt=self.cfg.max_dt)
        except RecordingError as exc:
            raise ValueError(str(exc)) from None
        self._bad_seen = 0
        self._bad_logged: set[str] = set()
        if self.reader.unpaired:
            ctx.count("unpaired_frames", self.reader.unpaired)
            ctx.log.warning("%s: %d colour images without a depth image within %g s", self.cfg.path,
                            self.reader.unpaired, self.cfg.max_dt)
        if not len(self.reader):
            self._report_bad()
            raise ValueError(f"{self.cfg.path}: no colour image of {self.reader.topics.rgb} has a depth image of "
                             f"{self.reader.topics.depth} within max_dt {self.cfg.max_dt:g} s")
        self._frames = None
        self._seq = 0
        self._emitted_this_pass = 0
        self._pacer = ReplayPacer(self.cfg.speed, self.cfg.max_gap_s, ctx.count, self._stop)
        self._report_bad()
        self._stop.clear()

    def _report_bad(self) -> None:
        """Count and log the bad messages found since the last call."""
        new = self.reader.bad[self._bad_seen:]
        if new:
            self.ctx.count("bad_frames", len(new))
            for b in new:
                if b.where not in self._bad_logged:  # once per message, not once per loop
                    self._bad_logged.add(b.where)
                    self.ctx.log.warning("skipping bad message: %s: %s", b.where, b.reason)
        self._bad_seen = len(self.reader.bad)

    def read(self) -> Frame | None:
        while not self._stop.is_set():
            if self._frames is None:
                self._frames = iter(self.reader)
                self._emitted_this_pass = 0
                self._pacer.restart()
            f = next(self._frames, None)
            self._report_bad()
            if f is None:
                self._frames = None
                if self._emitted_this_pass == 0:
                    raise ValueError(f"{self.cfg.path}: no good frame in the bag ({len(self.reader)} pairs, all bad)")
                if not self.cfg.loop:
                    return None
                continue
            self._emitted_this_pass += 1
            if self.cfg.rate == "realtime":
                self._pacer.wait(f.t_wall_ns)
            out = Frame.create(seq=self._seq, source_id=f.source_id, intrinsics=f.intrinsics, rgb=f.rgb,
                               depth=f.depth, t_wall_ns=f.t_wall_ns)
            self._seq += 1
            return out
        return None

    def interrupt(self) -> None:
        """The graph is stopping: end a pacing wait now."""
        self._stop.set()

    def close(self) -> None:
        if self._frames is not None and hasattr(self._frames, "close"):
            self._frames.close()
        self._frames = None
        self.reader = None
