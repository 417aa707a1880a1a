"""Sink 'null': takes frames and does nothing (benchmarks, dry runs)."""
from __future__ import annotations

from dataclasses import dataclass

from ..frame import Frame
from ..stage import StageContext


@dataclass
class NullConfig:
    pass


class NullSink:
    ROLE = "sink"
    Config = NullConfig
    READS = ()

    def __init__(self, config: NullConfig | None = None) -> None:
        self.frames = 0

    def open(self, ctx: StageContext) -> None:
        pass

    def consume(self, frame: Frame) -> None:
        self.frames += 1

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass
