"""Sink 'recorder': writes frames into a crash-safe recording (docs/recording-format.md)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..frame import Frame
from ..recording import RecordingWriter
from ..stage import InputPolicy, StageContext


@dataclass
class RecorderConfig:
    #: output directory; {run} becomes this run's id (its start time)
    out: str = "out/runs/{run}/recording"
    #: store the predicted labels (frame.labels) in pred/
    store_pred: bool = True
    #: store ground truth (frame.gt_labels) in labels/
    store_gt: bool = True
    #: new = refuse an existing recording; append = continue it
    mode: str = "new"
    #: fsync every file (slower; survives power loss, not only a crash)
    fsync: bool = False
    #: PNG compression level 0-9
    png_level: int = 1
    #: frames the recorder may fall behind a live source before the chain waits for it (lossless;
    #: 120 = 4 s at 30 Hz, about 110 MB at 256x212)
    queue_frames: int = 120

    def validate(self) -> None:
        if not 1 <= self.queue_frames <= 10000:
            raise ValueError(f"queue_frames: expected 1..10000, got {self.queue_frames}")
        if self.mode not in ("new", "append"):
            raise ValueError(f"mode: expected 'new' or 'append', got {self.mode!r}")
        if not 0 <= self.png_level <= 9:
            raise ValueError(f"png_level: expected 0..9, got {self.png_level}")


class RecorderSink:
    ROLE = "sink"
    Config = RecorderConfig
    READS = ("rgb", "depth")
    #: PNG encoding and writes run beside the chain, on spare CPU
    background = True

    def __init__(self, config: RecorderConfig) -> None:
        from ..rundir import expand

        self.cfg = dataclasses.replace(config, out=expand(config.out))
        # lossless, behind a queue of its own: a live chain never waits for a disk hiccup
        self.input = InputPolicy("block", config.queue_frames)
        self.writer: RecordingWriter | None = None

    def open(self, ctx: StageContext) -> None:
        from ..recording.writer import check_target

        self.ctx = ctx
        # at start, not at the first frame: a run must not fail once the drone is in the air
        check_target(self.cfg.out, self.cfg.mode)

    def consume(self, frame: Frame) -> None:
        if self.writer is None:
            # The first frame tells the geometry of the recording.
            self.writer = RecordingWriter(
                self.cfg.out, frame.intrinsics, source_id=frame.source_id, mode=self.cfg.mode,
                fsync=self.cfg.fsync, png_level=self.cfg.png_level,
            )
        if not self.cfg.store_gt and frame.gt_labels is not None:
            frame = _without_gt(frame)
        self.writer.write(frame, pred=frame.labels if self.cfg.store_pred else None)

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _without_gt(frame: Frame) -> Frame:
    return dataclasses.replace(frame, gt_labels=None)
