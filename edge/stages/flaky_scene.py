"""Source 'flaky_scene': the analytic scene with injected camera faults, for fault drills.

A real camera fails by raising from its driver (USB transfer error) or by a read that
never returns (driver hang). This source reproduces both at chosen frame numbers, once
each, so that the reopen path (graph.reopen, edge/supervise.py) and the systemd watchdog
can be exercised end to end through `arborseg run` without hardware. A reopened camera
carries on where it was: frame numbers keep rising and no frame is repeated.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

from ..frame import Frame
from ..stage import StageContext
from .scene import AnalyticSceneSource, SceneConfig


@dataclass
class FlakySceneConfig(SceneConfig):
    #: frame numbers at which read() raises OSError, as a camera that dies (each fires once)
    die_at: list[int] = field(default_factory=list)
    #: frame numbers at which read() blocks, as a driver that hangs (each fires once)
    stall_at: list[int] = field(default_factory=list)
    #: how long a stalled read blocks unless the source is closed first
    stall_for_s: float = 60.0

    def validate(self) -> None:
        super().validate()
        if any(k < 0 for k in self.die_at + self.stall_at):
            raise ValueError(f"die_at: frame numbers must be >= 0, got {self.die_at} / stall_at {self.stall_at}")
        if self.stall_for_s <= 0:
            raise ValueError(f"stall_for_s: must be > 0, got {self.stall_for_s}")


class FlakySceneSource(AnalyticSceneSource):
    ROLE = "source"
    Config = FlakySceneConfig

    def __init__(self, config: FlakySceneConfig) -> None:
        super().__init__(config)
        self._die = set(config.die_at)
        self._stall = set(config.stall_at)
        self._resume_at = 0
        self._closed = threading.Event()

    def open(self, ctx: StageContext) -> None:
        super().open(ctx)
        self.k = self._resume_at
        self._closed = threading.Event()

    def read(self) -> Frame | None:
        k, closed = self.k, self._closed
        if k in self._die:
            self._die.discard(k)
            raise OSError(f"injected fault: camera died before frame {k}")
        if k in self._stall:
            self._stall.discard(k)
            closed.wait(self.cfg.stall_for_s)
            if closed.is_set():  # abandoned by a reopen: this read's result is dropped
                raise OSError(f"injected fault: read of frame {k} hung until the source was closed")
        frame = super().read()
        self._resume_at = self.k
        return frame

    def close(self) -> None:
        self._closed.set()
        super().close()
