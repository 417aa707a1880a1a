"""Keeping a live source alive: a source that stalls or dies is closed and reopened.

A camera on a drone gets unplugged, its driver hangs, a USB hub browns out. The graph
must not stop for that: ``ReopeningSource`` wraps the real source, reads it with a stall
timeout, and on a stall or an exception closes it and opens it again with exponential
backoff. Frames then resume; the gap (reopens, stalls, errors, seconds without frames)
is counted. A read() that returns None still ends the stream: that is the source's
own decision, not a fault. Replay sources are not wrapped by default: a bad file there is an error to
report, not a fault to ride out.
"""
from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

from .backoff import Backoff
from .frame import Frame
from .stage import Source, StageContext, declared


@dataclass
class ReopenPolicy:
    stall_s: float = 2.0  # no frame for this long = stalled
    backoff_initial_s: float = 0.2
    backoff_max_s: float = 5.0
    max_reopens: int = 0  # 0 = forever


class SourceGaveUp(RuntimeError):
    pass


class ReopeningSource:
    ROLE = "source"

    def __init__(self, inner: Source, policy: ReopenPolicy | None = None) -> None:
        self.inner = inner
        self.policy = policy or ReopenPolicy()
        self.live = declared(inner).live
        self._reader: threading.Thread | None = None
        self._results: queue.Queue = queue.Queue(maxsize=1)
        self._want = threading.Event()
        self._closing = threading.Event()
        self._generation = 0

    def open(self, ctx: StageContext) -> None:
        self.ctx = ctx
        self.reopens = 0
        self._closing.clear()
        self.inner.open(ctx)
        self._start_reader()

    # The blocking read happens in a helper thread so that a driver call that never
    # returns cannot hold the graph; a stuck thread of an old generation is abandoned.
    def _start_reader(self) -> None:
        self._generation += 1
        gen = self._generation
        self._results = queue.Queue(maxsize=1)
        self._want = threading.Event()
        results, want = self._results, self._want

        def loop() -> None:
            while not self._closing.is_set() and gen == self._generation:
                if not want.wait(0.1):
                    continue
                want.clear()
                try:
                    item = ("frame", self.inner.read())
                except BaseException as exc:  # noqa: BLE001 - handed to read()
                    item = ("error", exc)
                if gen != self._generation:
                    return
                results.put(item)
                if item[0] == "error" or item[1] is None:
                    return

        self._reader = threading.Thread(target=loop, name=f"read:{self.ctx.name}", daemon=True)
        self._reader.start()

    def read(self) -> Frame | None:
        while not self._closing.is_set():
            self._want.set()
            try:
                kind, value = self._results.get(timeout=self.policy.stall_s)
            except queue.Empty:
                self.ctx.count("stalls", 1)
                self.ctx.log.warning("no frame for %.1f s; reopening the source", self.policy.stall_s)
                self._reopen()
                continue
            if kind == "frame":
                return value  # a frame, or None: the source itself says the stream is over
            else:
                self.ctx.count("errors", 1)
                self.ctx.log.warning("source failed (%s: %s); reopening", type(value).__name__, value)
            self._reopen()
        return None

    def _reopen(self) -> None:
        t0 = time.monotonic()
        backoff = Backoff(self.policy.backoff_initial_s, self.policy.backoff_max_s)
        self._generation += 1  # abandon the current reader
        while not self._closing.is_set():
            if self.policy.max_reopens and self.reopens >= self.policy.max_reopens:
                raise SourceGaveUp(f"gave up after {self.reopens} reopen attempts")
            self.reopens += 1
            self.ctx.count("reopens", 1)
            try:
                self.inner.close()
            except Exception as exc:  # noqa: BLE001 - a dead device may fail to close
                self.ctx.log.debug("close during reopen failed: %s", exc)
            try:
                self.inner.open(self.ctx)
            except Exception as exc:  # noqa: BLE001
                delay = backoff.next_delay()
                self.ctx.log.warning("reopen failed (%s); next try in %.1f s", exc, delay)
                self._closing.wait(delay)
                continue
            self._start_reader()
            self.ctx.count("gap_ms", int((time.monotonic() - t0) * 1000))
            return

    def interrupt(self) -> None:
        """The graph is stopping: leave any read or reopen loop now."""
        self._closing.set()
        declared(self.inner).interrupt()

    def close(self) -> None:
        self._closing.set()
        self._generation += 1
        self.inner.close()
