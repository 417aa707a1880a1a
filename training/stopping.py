"""Stopping a training run between batches: a stop signal becomes a checkpoint and an exception.

Torch-free, so that the CLI can name the exception without importing the trainer.
"""
from __future__ import annotations

import signal
import threading
import time
from pathlib import Path


class TrainingStopped(Exception):
    """A stop signal ended the run at a batch boundary, after the checkpoint of its position."""

    def __init__(self, signum: int, phase: str, epoch: int, epochs: int, batches: int, full: int,
                 checkpoint: Path) -> None:
        self.signum, self.checkpoint = signum, checkpoint
        super().__init__(f"stopped by {signal.Signals(signum).name} in phase {phase}, epoch {epoch + 1} of {epochs}, "
                         f"after batch {batches} of {full}; its position is in {checkpoint}")


class StopSignals:
    """SIGTERM and SIGINT, while installed, only ask the run to stop (``signum``). The same stop often
    arrives twice at once: a process group's signal (Ctrl-C, ``kill -- -PGID``, a service manager's
    stop) reaches a recipe both directly and forwarded by the job above it. So a signal within
    ``REPEAT_S`` of the first is that same stop; a later one acts as it would have without these
    handlers (a second Ctrl-C ends the run at once). Installed from the main thread of a single
    process only: signal handlers exist in the main thread, and under DDP the ranks would stop at
    different batches."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)
    REPEAT_S = 2.0

    def __init__(self) -> None:
        self.signum: int | None = None
        self._first = 0.0
        self._previous: dict = {}

    def install(self, enabled: bool = True) -> "StopSignals":
        if enabled and threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._request) for s in self.SIGNALS}
        return self

    def _request(self, signum, frame) -> None:
        now = time.monotonic()
        if self.signum is None:
            self.signum, self._first = signum, now
            return
        if now - self._first < self.REPEAT_S:
            return
        self.restore()
        signal.raise_signal(signum)

    def restore(self) -> None:
        """Puts the handlers before ours back. After a stop, not before its repeats are over: a run
        can checkpoint and end within the milliseconds between the group's signal and the forwarded
        one, and that repeat must not meet the default handler and kill the process on its way out."""
        if self.signum is not None and self._previous:
            time.sleep(max(0.0, self._first + self.REPEAT_S - time.monotonic()))
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}


class PauseCounter:
    """Counts SIGCONT: the process was paused (SIGSTOP, Ctrl-Z's SIGTSTP) and has been continued. The
    kernel continues the process whatever the handler; counting it lets the epoch's clock leave the
    batch the pause fell in out of the training rate, where the hours paused would otherwise count as
    computing. Main thread only, as every signal handler."""

    def __init__(self) -> None:
        self.count = 0
        self._previous = None

    def install(self, enabled: bool = True) -> "PauseCounter":
        if enabled and threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGCONT, self._continued)
        return self

    def _continued(self, signum, frame) -> None:
        self.count += 1

    def restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGCONT, self._previous)
            self._previous = None
