"""Stage 'cleanup': writes frame.depth_clean (see edge.depth.cleanup for the steps)."""
from __future__ import annotations

from ..depth.cleanup import CleanupConfig, clean_depth
from ..frame import Frame
from ..stage import StageContext


class CleanupStage:
    ROLE = "stage"
    Config = CleanupConfig
    READS = ("depth",)
    WRITES = ("depth_clean",)

    def __init__(self, config: CleanupConfig) -> None:
        self.cfg = config

    def open(self, ctx: StageContext) -> None:
        self.ctx = ctx

    def process(self, frame: Frame) -> Frame:
        clean = clean_depth(frame.depth, self.cfg)
        return frame.derive(depth_clean=clean)

    def close(self) -> None:
        pass
