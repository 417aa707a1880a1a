"""What the ground station holds of one publisher (robot/camera): statistics, info, last frames."""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

from ..zenoh import schema
from .monitor import StreamStats

#: decoded frames kept per stream and source: enough to pair a preview with its labels
KEEP_FRAMES = {schema.LABELS: 8, schema.MASKED_DEPTH: 8, schema.COLOR: 3, schema.DEPTH: 3, schema.OVERLAY: 3}


def new_streams() -> dict[str, StreamStats]:
    # stats come once a second: a rate over 2 s would read 0 or 1 Hz by the phase of the window
    return {s: StreamStats(every_frame=s in (schema.LABELS, schema.MASKED_DEPTH),
                           window_s=5.0 if s == schema.STATS else 2.0) for s in schema.STREAMS}


def incomplete(info: dict | None) -> bool:
    """No info yet, or one sent before the edge's first frame (intrinsics null): ask again."""
    return info is None or (isinstance(info, dict) and "intrinsics" in info and info["intrinsics"] is None)


@dataclass
class Source:
    """What the station knows of one publisher (robot/camera)."""

    robot: str
    camera: str
    streams: dict[str, StreamStats] = field(default_factory=new_streams)
    info: dict | None = None
    stats_doc: dict | None = None
    fractions: dict[str, float] | None = None
    #: class table id of the last labels (attachment ``classes``)
    classes: str = "tree6/v1"
    #: stream -> seq -> decoded frame (labels/depth arrays) or payload (JPEG bytes), oldest first
    frames: dict[str, OrderedDict] = field(default_factory=lambda: {s: OrderedDict() for s in KEEP_FRAMES})
    #: samples of this source dropped from the full receive queue
    dropped: int = 0
    bad_samples: int = 0
    info_next_s: float = 0.0
    info_wait_s: float = 1.0
    # what was computed from which decoded arrays: a cache entry holds its inputs and is used only
    # while they are the very objects held (a seq can come again, after a restart)
    _hint: tuple | None = None
    _span: tuple | None = None
    _encoded: OrderedDict = field(default_factory=OrderedDict)

    @property
    def name(self) -> str:
        return f"{self.robot}/{self.camera}"

    def info_due(self, now: float, retry_max_s: float) -> bool:
        """Whether to ask this source for its info document now (and when next)."""
        if not incomplete(self.info) or now < self.info_next_s:
            return False
        # a publisher appeared after we started: discover what it is, backing off
        # so that one without a queryable does not stall the decoding
        self.info_next_s = now + self.info_wait_s
        self.info_wait_s = min(2 * self.info_wait_s, retry_max_s)
        return True

    def keep(self, stream: str, seq: int, value) -> None:
        ring = self.frames[stream]
        if ring and seq < max(ring) - KEEP_FRAMES[stream]:
            ring.clear()  # seq went far back: the publisher restarted
        ring[seq] = value
        ring.move_to_end(seq)
        while len(ring) > KEEP_FRAMES[stream]:
            ring.popitem(last=False)

    def view_seq(self) -> int | None:
        """The frame the page shows: the newest with labels and every picture stream this source
        sends; else the newest with labels and a color image (or overlay); else the newest labels."""
        labels = self.frames[schema.LABELS]
        sent = [k for k in (schema.MASKED_DEPTH, schema.COLOR, schema.DEPTH, schema.OVERLAY) if self.frames[k]]
        complete = [s for s in labels if all(s in self.frames[k] for k in sent)]
        if complete:
            return max(complete)
        for stream in (schema.COLOR, schema.OVERLAY):
            both = [s for s in self.frames[stream] if s in labels]
            if both:
                return max(both)
        return max(labels) if labels else None
