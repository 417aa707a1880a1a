"""Source, Stage and Sink protocols, and the context the runner hands each of them.

A stage is a thin adapter: it owns its resources (files, sessions, sockets) between
open() and close(), and turns frames into frames. It does not time itself or count
its own throughput: the runner does (see edge.metrics). What a stage wants to report
beyond that (a fallback taken, a send error) goes through ``ctx.count``.

What a kind declares, as class attributes (edge.config checks them before anything runs,
the runner builds the edges from them):

- ``ROLE``: "source", "stage" or "sink"; ``Config``: its settings dataclass (the schema);
- ``READS``: the Frame fields it needs; an entry that is a tuple means "at least one of";
  ``WRITES``: the Frame fields it fills in. A stage whose needs depend on its settings
  defines ``reads(config)`` / ``writes(config)`` instead. A chain in which a stage reads a
  field no earlier stage writes is a config error;
- ``facts(config)``: what the fields it writes hold, as ``{field: {key: value}}`` (the hha stage: its
  encoding and ranges, or the bundle it takes them from); ``check_inputs(config, facts)``: a reader's
  check of those facts, given ``{field: facts}`` for the fields written before it, each with the key
  ``stage`` naming the writer. A ValueError is a config error of the reader. So a stage checks what
  it is fed without reading another stage's settings;
- sources: ``live`` (delivers at capture pace: the newest frame wins at the chain's entry),
  ``replay`` (plays a file: a fault there is an error to report, so ``graph.reopen = "auto"``
  does not reopen it), ``reconnects_itself`` (reopens its own device, so it is not wrapped
  again) and ``interrupt()`` (the graph is stopping: leave a blocking read now);
- sinks: ``input`` (an InputPolicy for its own mailbox) and ``background`` (its thread runs
  at a lower priority).

``declared(kind_or_stage)`` reads all of these, with the default of each one a kind leaves out;
nothing else looks them up.
"""
from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Protocol, runtime_checkable

if TYPE_CHECKING:  # annotations only: edge.config reads the declarations without numpy
    from .frame import Frame

POLICIES = ("latest", "block")


@dataclass(frozen=True)
class InputPolicy:
    """How a sink's own mailbox behaves: ``latest`` keeps the newest ``capacity`` frames and drops
    (counts) the oldest, so the sink never holds the chain; ``block`` is lossless and makes the
    chain wait only once ``capacity`` frames are queued."""

    policy: str
    capacity: int

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"input policy must be one of {POLICIES}, got {self.policy!r}")
        if self.capacity < 1:
            raise ValueError(f"input capacity must be >= 1, got {self.capacity}")


#: a sink that wants only the newest frame (publishers, hint senders)
NEWEST = InputPolicy("latest", 1)

#: how a graph runs (GraphConfig's mode, policy and chain), checked the same way by the config reader
#: and by a runner built in code
GRAPH_MODES = ("threaded", "sequential")
EDGE_POLICIES = ("auto", "latest", "block")
CHAIN_MODES = ("threads", "one")


def graph_option_problems(mode: str, policy: str, chain: str) -> list[str]:
    """One message per unknown mode, policy or chain, each starting with its key."""
    out = []
    for key, value, allowed in (("mode", mode, GRAPH_MODES), ("policy", policy, EDGE_POLICIES),
                                ("chain", chain, CHAIN_MODES)):
        if value not in allowed:
            choices = ", ".join(f"{a!r}" for a in allowed[:-1]) + f" or {allowed[-1]!r}"
            out.append(f"graph.{key}: expected {choices}, got {value!r}")
    return out


#: how much lower a background thread runs (nice increment): it takes spare CPU, not the chain's
BACKGROUND_NICE = 10


Need = str | tuple[str, ...]


def _no_fields(config) -> tuple:
    return ()


def _no_facts(config) -> dict[str, dict]:
    return {}


def _accepts_anything(config, facts: dict[str, dict]) -> None:
    return None


def _nothing_to_interrupt() -> None:
    return None


@dataclass(frozen=True)
class Declared:
    """What a stage kind (the class) or a stage (an instance) declares, every omission replaced by
    its default. ``reads``, ``writes`` and ``facts`` take the stage's settings; ``live`` and
    ``interrupt`` are what the object given holds (a source may set ``live`` from its settings)."""

    role: str | None = None
    config_class: type | None = None
    reads: Callable[[object], tuple[Need, ...]] = _no_fields
    writes: Callable[[object], tuple[str, ...]] = _no_fields
    facts: Callable[[object], dict[str, dict]] = _no_facts
    #: ``check_inputs(config, facts)``: raises ValueError when what it is fed does not fit
    check_inputs: Callable[[object, dict[str, dict]], None] = _accepts_anything
    live: bool = False
    replay: bool = False
    reconnects_itself: bool = False
    interrupt: Callable[[], None] = _nothing_to_interrupt
    #: None: the graph's own policy for this sink's mailbox
    input: InputPolicy | None = None
    background: bool = False


_DEFAULTS = Declared()


def _per_config(obj, hook: str, constant: str) -> Callable[[object], tuple]:
    """``hook(config)`` where the kind defines it, else its constant tuple (empty when absent)."""
    fn = getattr(obj, hook, None)
    if fn is not None:
        return lambda config: tuple(fn(config))
    value = tuple(getattr(obj, constant, ()))
    return lambda config: value


def declared(obj) -> Declared:
    """The declarations of a stage kind or a stage object (see the module docstring)."""
    facts = getattr(obj, "facts", None)
    d = _DEFAULTS
    return Declared(
        role=getattr(obj, "ROLE", d.role),
        config_class=getattr(obj, "Config", d.config_class),
        reads=_per_config(obj, "reads", "READS"),
        writes=_per_config(obj, "writes", "WRITES"),
        facts=(lambda config: dict(facts(config))) if facts is not None else d.facts,
        check_inputs=getattr(obj, "check_inputs", d.check_inputs),
        live=bool(getattr(obj, "live", d.live)),
        replay=bool(getattr(obj, "replay", d.replay)),
        reconnects_itself=bool(getattr(obj, "reconnects_itself", d.reconnects_itself)),
        interrupt=getattr(obj, "interrupt", d.interrupt),
        input=getattr(obj, "input", d.input),
        background=bool(getattr(obj, "background", d.background)),
    )


def run_in_background() -> bool:
    """Lower the calling thread's scheduling priority (Linux: nice is per thread). False where the
    system does not allow it; the thread then runs at normal priority."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + BACKGROUND_NICE))
        return True
    except (AttributeError, OSError):
        return False


@dataclass
class StageContext:
    """What the runner gives a stage at open()."""

    name: str
    count: Callable[[str, int], None] = field(default=lambda key, n=1: None)
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("arborseg"))


@runtime_checkable
class Source(Protocol):
    #: a source that delivers at capture pace (a camera, a realtime replay) feeds the chain with the
    #: 'latest' policy: the newest frame wins and the drops are counted; a fast replay with 'block'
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
    """A sink may declare ``input`` (an InputPolicy) for its own mailbox, and ``background = True``
    to run its thread at a lower priority (work that may trail the chain, such as writing files)."""

    def open(self, ctx: StageContext) -> None: ...

    def consume(self, frame: Frame) -> None: ...

    def flush(self) -> None:
        """Make everything consumed so far durable/visible (called before close)."""

    def close(self) -> None: ...
