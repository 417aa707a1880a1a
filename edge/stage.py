"""Source, Stage and Sink protocols, and the context the runner hands each of them.

A stage is a thin adapter: it owns its resources (files, sessions, sockets) between
open() and close(), and turns frames into frames. It does not time itself or count
its own throughput: the runner does (see edge.metrics). What a stage wants to report
beyond that (a fallback taken, a send error) goes through ``ctx.count``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

from .frame import Frame


@dataclass
class StageContext:
    """What the runner gives a stage at open()."""

    name: str
    count: Callable[[str, int], None] = field(default=lambda key, n=1: None)
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("arborseg"))


@runtime_checkable
class Source(Protocol):
    #: live sources (cameras) feed their edge with the 'latest' policy; replay with 'block'
    live: bool

    def open(self, ctx: StageContext) -> None: ...

    def read(self) -> Frame | None:
        """The next frame, or None at the end of the stream. May block (a camera waits)."""

    def close(self) -> None: ...


@runtime_checkable
class Stage(Protocol):
    def open(self, ctx: StageContext) -> None: ...

    def process(self, frame: Frame) -> Frame | None:
        """Return the derived frame, or None to drop this frame (counted by the runner)."""

    def close(self) -> None: ...


@runtime_checkable
class Sink(Protocol):
    def open(self, ctx: StageContext) -> None: ...

    def consume(self, frame: Frame) -> None: ...

    def flush(self) -> None:
        """Make everything consumed so far durable/visible (called before close)."""

    def close(self) -> None: ...
