"""Source 'recorded': replays an arborseg recording or a TUM RGB-D sequence."""
from __future__ import annotations

import threading
from dataclasses import dataclass

from ..frame import Frame
from ..pacing import ReplayPacer
from ..recording import open_recording
from ..stage import StageContext


@dataclass
class RecordedConfig:
    #: recording directory (arborseg format) or TUM sequence folder
    path: str = ""
    #: auto | arborseg | tum
    format: str = "auto"
    #: fast = as fast as the graph takes frames; realtime = paced by the recorded timestamps
    rate: str = "fast"
    #: speed factor for rate = realtime (2.0 = twice as fast)
    speed: float = 1.0
    #: start again at the end
    loop: bool = False
    #: skip frames whose files are bad (counted) instead of stopping
    skip_bad: bool = False
    #: TUM camera calibration: default | fr1 | fr2 | fr3
    tum_camera: str = "default"
    #: rate = realtime: a jump between two frames' timestamps longer than this (seconds) is cut to
    #: one frame period and counted (timestamp_gaps), instead of being slept through
    max_gap_s: float = 1.0

    def validate(self) -> None:
        if not self.path:
            raise ValueError("path: a recording directory is required")
        if self.rate not in ("fast", "realtime"):
            raise ValueError(f"rate: expected 'fast' or 'realtime', got {self.rate!r}")
        if self.format not in ("auto", "arborseg", "tum"):
            raise ValueError(f"format: expected auto, arborseg or tum, got {self.format!r}")
        if not 0 < self.speed <= 1000:
            raise ValueError(f"speed: expected (0, 1000], got {self.speed}")
        if not 0 < self.max_gap_s <= 3600:
            raise ValueError(f"max_gap_s: expected (0, 3600] seconds, got {self.max_gap_s}")


#: the nominal frame period a cut timestamp gap is replaced by
#: decoded frames a looped replay keeps (64 MB: about 150 frames at 256x212, 40 at 512x424)
LOOP_KEEP_BYTES = 64 * 2**20


class RecordedSource:
    """Replay is lossless and deterministic: same frames, same order, every run.

    seq counts frames emitted (it keeps rising across loops); t_capture_ns is the host
    time the frame entered the graph, so latencies measure this pipeline; t_wall_ns
    keeps the recorded capture time.
    """

    ROLE = "source"
    Config = RecordedConfig
    WRITES = ("rgb", "depth", "gt_labels", "gravity", "camera_height", "pose")
    #: a replay's faults are errors to report, not a device to reopen
    replay = True

    def __init__(self, config: RecordedConfig) -> None:
        self.cfg = config
        self.reader = None
        self._stop = threading.Event()
        # paced by the recorded timestamps, a replay is a camera: newest frame wins downstream
        self.live = config.rate == "realtime"

    def open(self, ctx: StageContext) -> None:
        self.ctx = ctx
        self.reader = open_recording(self.cfg.path, self.cfg.format, skip_bad=self.cfg.skip_bad, tum_camera=self.cfg.tum_camera)
        if len(self.reader) == 0 and not self.reader.bad:
            raise ValueError(f"{self.cfg.path}: the recording holds no frames")
        self._i = 0
        #: the recording's index of the frame read last
        self.index = -1
        self._seq = 0
        self._bad_seen = len(self.reader.bad)
        self._pacer = ReplayPacer(self.cfg.speed, self.cfg.max_gap_s, ctx.count, self._stop)
        self._bad_logged: set[int] = set()
        self._loaded: dict[int, object] = {}
        self._loaded_bytes = 0
        self._stop.clear()
        if self._bad_seen:
            ctx.count("bad_frames", self._bad_seen)
            for bad in self.reader.bad:
                ctx.log.warning("skipping bad frame: %s: %s", bad.where, bad.reason)

    def read(self) -> Frame | None:
        r = self.reader
        bad_in_a_row = 0
        while True:
            if self._stop.is_set():
                return None
            if self._i >= len(r):
                if not self.cfg.loop or len(r) == 0:
                    return None
                self._i = 0
                self._pacer.restart()
            i = self._i
            self._i += 1
            self.index = i
            try:
                rec = self._loaded.get(i) or self._load(i)
            except Exception as exc:
                if not self.cfg.skip_bad:
                    raise
                self.ctx.count("bad_frames", 1)
                if i not in self._bad_logged:  # once per frame, not once per loop
                    self._bad_logged.add(i)
                    self.ctx.log.warning("skipping bad frame: %s", exc)
                bad_in_a_row += 1
                if bad_in_a_row >= len(r):
                    raise ValueError(f"{self.cfg.path}: no good frame in a whole pass over the recording "
                                     f"({len(r)} frames, all bad)") from None
                continue
            break
        f = rec.frame
        if self.cfg.rate == "realtime":
            self._pacer.wait(f.t_wall_ns)
        out = Frame.create(
            seq=self._seq,
            source_id=f.source_id,
            intrinsics=f.intrinsics,
            rgb=f.rgb,
            depth=f.depth,
            t_wall_ns=f.t_wall_ns,
            gravity=f.gravity,
            camera_height=f.camera_height,
            pose=f.pose,
            gt_labels=f.gt_labels,
        )
        self._seq += 1
        return out

    def _load(self, i: int):
        """Frame i decoded; a looped replay keeps what it decoded (up to LOOP_KEEP_BYTES), so later
        passes do not decode the same PNGs again."""
        rec = self.reader.load(i)
        if self.cfg.loop:
            f = rec.frame
            size = sum(a.nbytes for a in (f.rgb, f.depth, f.gt_labels, rec.pred) if a is not None)
            if self._loaded_bytes + size <= LOOP_KEEP_BYTES:
                self._loaded[i] = rec
                self._loaded_bytes += size
        return rec

    def interrupt(self) -> None:
        """The graph is stopping: end a pacing wait now."""
        self._stop.set()

    def close(self) -> None:
        self.reader = None
        self._loaded = {}
