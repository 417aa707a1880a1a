"""Sink 'overlay': writes overlay images (colour + predicted classes, captioned, with the class legend)
for people to look at.

Rate-limited (an image every ``period_s`` seconds of capture time), written atomically,
and with ground truth beside the prediction when the frame carries it.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..atomic import atomic_write
from ..classes import TABLES
from ..drawing import captioned, legend, overlay
from ..frame import Frame
from ..stage import NEWEST, StageContext



@dataclass
class OverlayConfig:
    #: output directory
    out: str = "out/overlay"
    #: at most one image per this many seconds of capture time (0 = every frame)
    period_s: float = 0.5
    #: jpg or png
    format: str = "jpg"
    #: blend weight of the class colours
    alpha: float = 0.5
    #: class table of the labels
    classes: str = "tree6"
    #: keep at most this many images (oldest removed first; 0 = keep all)
    keep: int = 200

    def validate(self) -> None:
        if self.keep < 0:
            raise ValueError(f"keep: expected >= 0 (0 = keep all), got {self.keep}")
        if not 0 <= self.period_s <= 3600:
            raise ValueError(f"period_s: expected 0..3600 seconds, got {self.period_s}")
        if self.format not in ("jpg", "png"):
            raise ValueError(f"format: expected 'jpg' or 'png', got {self.format!r}")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha: expected 0..1, got {self.alpha}")
        if self.classes not in TABLES:
            raise ValueError(f"classes: expected one of {', '.join(TABLES)}, got {self.classes!r}")


def overlay_panel(frame: Frame, table, alpha: float) -> np.ndarray | None:
    """RGB picture: the prediction overlay, and the ground-truth overlay beside it when known, each
    under a caption, above the class legend."""
    if frame.labels is None and frame.gt_labels is None:
        return None
    panels = []
    if frame.labels is not None:
        panels.append(captioned(overlay(frame.rgb, frame.labels, table, alpha), f"prediction  #{frame.seq}"))
    if frame.gt_labels is not None:
        panels.append(captioned(overlay(frame.rgb, frame.gt_labels, table, alpha), "ground truth"))
    row = np.concatenate(panels, axis=1)
    return np.concatenate([row, legend(table, row.shape[1])], axis=0)


class OverlaySink:
    ROLE = "sink"
    Config = OverlayConfig
    READS = ("rgb", ("labels", "gt_labels"))
    input = NEWEST
    #: image files may trail the chain; they take spare CPU, not the network's
    background = True

    def __init__(self, config: OverlayConfig) -> None:
        self.cfg = config

    def open(self, ctx: StageContext) -> None:
        from ..rundir import expand

        self.ctx = ctx
        self.dir = Path(expand(self.cfg.out))
        if self.dir.exists() and not self.dir.is_dir():
            raise ValueError(f"{self.dir}: is a file; overlay.out must be a folder")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.table = TABLES[self.cfg.classes]
        self._last_ns: int | None = None
        self._written: list[Path] = []

    def consume(self, frame: Frame) -> None:
        due = self._last_ns is None or frame.t_capture_ns - self._last_ns >= self.cfg.period_s * 1e9
        if not due:
            return
        panel = overlay_panel(frame, self.table, self.cfg.alpha)
        if panel is None:
            self.ctx.count("frames_without_labels", 1)
            return
        self._last_ns = frame.t_capture_ns
        ext = ".jpg" if self.cfg.format == "jpg" else ".png"
        ok, buf = cv2.imencode(ext, cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError(f"encoding an overlay of shape {panel.shape} failed")
        path = self.dir / f"{frame.seq:06d}{ext}"
        atomic_write(path, buf.tobytes())
        self.ctx.count("images", 1)
        self._written.append(path)
        if self.cfg.keep and len(self._written) > self.cfg.keep:
            old = self._written.pop(0)
            old.unlink(missing_ok=True)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass
