"""The stream-graph runner: source -> stage chain -> fan-out to sinks.

Two modes with the same graph and the same metrics:
- ``threaded``: a thread for the source, for each sink, and for the chain of stages (one
  thread per stage with ``chain = "threads"``, one for the whole chain with ``"one"``), a
  bounded Mailbox in front of each; a sink's mailbox follows the policy the sink declares;
- ``sequential``: one thread, frame by frame, deterministic (replay, tests, benchmarks).

The runner owns timing (per-stage latency, fps, capture-to-done latency) and drop
counts. A failing stage stops the whole graph the graceful way (the frames already past
it still reach the sinks); run() then raises GraphError naming the stage. A stop request
(SIGINT/SIGTERM from the CLI) stops the source, lets the frames in flight drain and
flushes every sink; a drain that takes too long is cut short so nothing can hang.
"""
from __future__ import annotations

import logging
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable

from .frame import Frame
from .mailbox import EOS, Mailbox
from .metrics import GraphMetrics, latency_parts
from .stage import Sink, Source, Stage, StageContext, declared, run_in_background

log = logging.getLogger("arborseg.runner")

ABORT_GRACE_S = 5.0
CHAIN_MODES = ("threads", "one")


class GraphError(RuntimeError):
    """A stage failed; ``stage`` names it."""

    def __init__(self, stage: str, exc: BaseException, tb: str = "") -> None:
        super().__init__(f"stage '{stage}' failed: {type(exc).__name__}: {exc}")
        self.stage = stage
        self.exc = exc
        self.tb = tb


@dataclass
class GraphOptions:
    mode: str = "threaded"  # threaded | sequential
    policy: str = "auto"  # auto (latest for live sources, block for replay) | latest | block
    queue_size: int = 4
    #: threads: a thread per chain stage (pipelined); one: the whole chain in one thread (no frame
    #: waits between stages, and no stage works on a frame a later one would drop)
    chain: str = "threads"
    max_frames: int | None = None
    duration_s: float | None = None
    drain_timeout_s: float = 10.0

    @classmethod
    def from_config(cls, graph, max_frames: int | None = None, duration_s: float | None = None) -> "GraphOptions":
        """The runner's options from a validated [graph] table (edge.config.GraphConfig)."""
        return cls(mode=graph.mode, policy=graph.policy, queue_size=graph.queue_size, chain=graph.chain,
                   max_frames=max_frames, duration_s=duration_s, drain_timeout_s=graph.drain_timeout_s)


@dataclass
class Graph:
    source: tuple[str, Source]
    stages: list[tuple[str, Stage]] = field(default_factory=list)
    sinks: list[tuple[str, Sink]] = field(default_factory=list)


class GraphRunner:
    def __init__(self, graph: Graph, options: GraphOptions | None = None) -> None:
        self.graph = graph
        self.opt = options or GraphOptions()
        if self.opt.mode not in ("threaded", "sequential"):
            raise ValueError(f"graph.mode: expected 'threaded' or 'sequential', got {self.opt.mode!r}")
        if self.opt.policy not in ("auto", "latest", "block"):
            raise ValueError(f"graph.policy: expected 'auto', 'latest' or 'block', got {self.opt.policy!r}")
        if self.opt.chain not in CHAIN_MODES:
            raise ValueError(f"graph.chain: expected one of {', '.join(CHAIN_MODES)}, got {self.opt.chain!r}")
        self.metrics = GraphMetrics()
        self._stop_source = threading.Event()  # graceful: stop reading, drain the rest
        self._abort = threading.Event()  # hard: everyone leaves now
        self._error: GraphError | None = None
        self._error_lock = threading.Lock()
        self._opened: list[tuple[str, object]] = []
        #: the source said its stream is over (a finite replay), rather than a limit or a stop
        self.source_ended = False
        names = [graph.source[0]] + [n for n, _ in graph.stages] + [n for n, _ in graph.sinks]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"graph: stage names must be unique, repeated: {sorted(dup)}")

    # -- control ---------------------------------------------------------------------
    def request_stop(self) -> None:
        """Graceful stop: the source stops, frames in flight drain, sinks flush."""
        if self._stop_source.is_set():
            self._abort.set()  # a second request: stop now
        self._stop_source.set()
        declared(self.graph.source[1]).interrupt()

    @property
    def policy(self) -> str:
        if self.opt.policy != "auto":
            return self.opt.policy
        return "latest" if declared(self.graph.source[1]).live else "block"

    def _fail(self, stage: str, exc: BaseException) -> None:
        """Record the first failure and stop the graph the graceful way: the source stops, and
        the frames already past the failing stage still reach every sink (the drain timeout
        still bounds it)."""
        with self._error_lock:
            if self._error is None:
                self._error = GraphError(stage, exc, traceback.format_exc())
                log.error("stage '%s' failed: %s", stage, exc)
        self._stop_source.set()
        try:
            declared(self.graph.source[1]).interrupt()
        except Exception as err:  # noqa: BLE001 - stopping must go on
            log.debug("interrupting the source failed: %s", err)

    def _discard_until_end(self, inbox: Mailbox) -> None:
        """After a failure: keep taking (and dropping) what arrives, so no producer waits on a
        mailbox nobody empties, until the end marker comes."""
        while inbox.get(stop=self._abort) is not EOS:
            pass

    # -- lifecycle -------------------------------------------------------------------
    def _open_all(self) -> None:
        m = self.metrics
        src_name, _ = self.graph.source
        self._chain = [n for n, _ in self.graph.stages]
        m.add_stage(src_name, "source")
        for n, _ in self.graph.stages:
            m.add_stage(n, "stage")
        for n, _ in self.graph.sinks:
            m.add_stage(n, "sink")
        # Consumers first, the source last: a camera starts streaming only when everything
        # downstream is ready to take frames.
        order = list(reversed(self.graph.sinks)) + list(reversed(self.graph.stages)) + [self.graph.source]
        for name, obj in order:
            try:
                obj.open(StageContext(name=name, count=m.counter(name), log=logging.getLogger(f"arborseg.{name}")))
            except BaseException as exc:  # noqa: BLE001 - reported with the stage's name
                self._close_all()
                raise GraphError(name, exc, traceback.format_exc()) from exc
            self._opened.append((name, obj))

    def _close_all(self) -> None:
        while self._opened:
            name, obj = self._opened.pop()
            try:
                obj.close()
            except Exception as exc:  # noqa: BLE001
                log.warning("closing '%s' failed: %s", name, exc)

    def run(self, on_tick: Callable[[GraphMetrics], None] | None = None, tick_s: float = 0.5) -> dict:
        """Run to the end of the stream (or a stop); return the metrics summary."""
        self._open_all()
        try:
            if self.opt.mode == "sequential":
                self._run_sequential(on_tick, tick_s)
            else:
                self._run_threaded(on_tick, tick_s)
        finally:
            self.metrics.finished_ns = time.monotonic_ns()
            self._close_all()
        if self._error is not None:
            raise self._error
        return self.metrics.summary()

    # -- helpers shared by both modes ------------------------------------------------
    def _limits_reached(self, n_read: int, t0: int) -> bool:
        if self.opt.max_frames is not None and n_read >= self.opt.max_frames:
            return True
        if self.opt.duration_s is not None and (time.monotonic_ns() - t0) / 1e9 >= self.opt.duration_s:
            return True
        return False

    def _read(self, name: str, source: Source) -> Frame | None:
        t = time.monotonic_ns()
        frame = source.read()
        if frame is not None:
            t1 = time.monotonic_ns()
            self.metrics.stages[name].record(t, t1)  # no CPU time: a paced source mostly waits
            frame.marks[name] = (t, t1)
        return frame

    def _process(self, name: str, stage: Stage, frame: Frame) -> Frame | None:
        t, c = time.monotonic_ns(), time.thread_time_ns()
        out = stage.process(frame)
        t1 = time.monotonic_ns()
        cpu = time.thread_time_ns() - c
        sm = self.metrics.stages[name]
        sm.record(t, t1, cpu)
        if out is None:
            sm.dropped_by_stage += 1
        else:
            out.marks[name] = (t, t1)
            out.cpu_ns[name] = cpu
        return out

    def _consume(self, name: str, sink: Sink, frame: Frame) -> None:
        t, c = time.monotonic_ns(), time.thread_time_ns()
        sink.consume(frame)
        t1 = time.monotonic_ns()
        cpu = time.thread_time_ns() - c
        self.metrics.stages[name].record(t, t1, cpu)
        self.metrics.sink_done(name, frame.t_capture_ns, t1,
                               latency_parts(frame, self._chain, t, t1, cpu))

    # -- sequential ------------------------------------------------------------------
    def _run_sequential(self, on_tick, tick_s) -> None:
        src_name, source = self.graph.source
        t0 = time.monotonic_ns()
        last_tick = t0
        n = 0
        current = src_name
        try:
            while not self._stop_source.is_set() and not self._limits_reached(n, t0):
                current = src_name
                frame = self._read(src_name, source)
                if frame is None:
                    self.source_ended = True
                    break
                n += 1
                for name, stage in self.graph.stages:
                    current = name
                    frame = self._process(name, stage, frame)
                    if frame is None:
                        break
                if frame is None:
                    continue
                self.metrics.chain_done(frame.t_capture_ns, time.monotonic_ns())
                for name, sink in self.graph.sinks:
                    current = name
                    self._consume(name, sink, frame)
                if on_tick is not None and time.monotonic_ns() - last_tick >= tick_s * 1e9:
                    last_tick = time.monotonic_ns()
                    on_tick(self.metrics)
        except BaseException as exc:  # noqa: BLE001
            self._fail(current, exc)
        self._flush_sinks()

    def _flush_sinks(self) -> None:
        for name, sink in self.graph.sinks:
            try:
                sink.flush()
            except BaseException as exc:  # noqa: BLE001
                self._fail(name, exc)

    # -- threaded --------------------------------------------------------------------
    def _sink_mailbox(self, name: str, sink: Sink, policy: str, capacity: int) -> Mailbox:
        """A sink's own mailbox. Behind a live source (policy 'auto' resolved to 'latest') each sink
        gets the input policy it declares, so a slow sink never holds the chain and a lossless one
        queues on its own; a fast replay stays lossless everywhere, and an explicit graph.policy
        applies to every edge."""
        own = declared(sink).input
        if self.opt.policy == "auto" and policy == "latest" and own is not None:
            return Mailbox(f"->{name}", own.capacity, own.policy)
        return Mailbox(f"->{name}", capacity, policy)

    def _segments(self) -> list[list[int]]:
        """The chain's stages grouped by thread: one thread each ('threads'), or all in one ('one')."""
        n = len(self.graph.stages)
        if not n:
            return []
        return [list(range(n))] if self.opt.chain == "one" else [[i] for i in range(n)]

    def _run_threaded(self, on_tick, tick_s) -> None:
        g = self.graph
        policy = self.policy
        cap = self.opt.queue_size
        segments = self._segments()
        names = [g.source[0]] + [n for n, _ in g.stages]
        # the mailbox in front of each segment: a->b, b the segment's first stage
        chain_in: list[Mailbox] = [Mailbox(f"{names[seg[0]]}->{names[seg[0] + 1]}", cap, policy) for seg in segments]
        sink_in: list[Mailbox] = [self._sink_mailbox(n, sink, policy, cap) for n, sink in g.sinks]
        last = names[-1]
        for mb, (n, _) in zip(sink_in, g.sinks):
            mb.name = f"{last}->{n}"
        self.metrics.edges = {mb.name: mb for mb in chain_in + sink_in}

        def emit(outs: list[Mailbox], item) -> None:
            for mb in outs:
                mb.put(item, stop=self._abort)

        def fan_out(item) -> None:
            if item is not EOS:
                self.metrics.chain_done(item.t_capture_ns, time.monotonic_ns())
            emit(sink_in, item)

        first_out = [chain_in[0]] if chain_in else None

        def source_loop() -> None:
            name, source = g.source
            t0 = time.monotonic_ns()
            n = 0
            try:
                while not self._stop_source.is_set() and not self._limits_reached(n, t0):
                    frame = self._read(name, source)
                    if frame is None:
                        self.source_ended = True
                        break
                    n += 1
                    if first_out is not None:
                        emit(first_out, frame)
                    else:
                        fan_out(frame)
            except BaseException as exc:  # noqa: BLE001
                self._fail(name, exc)
            finally:
                if first_out is not None:
                    emit(first_out, EOS)
                else:
                    fan_out(EOS)

        def stage_loop(k: int) -> None:
            inbox = chain_in[k]
            forward = (lambda item: emit([chain_in[k + 1]], item)) if k + 1 < len(chain_in) else fan_out
            name = g.stages[segments[k][0]][0]
            try:
                while True:
                    item = inbox.get(stop=self._abort)
                    if item is EOS:
                        break
                    for i in segments[k]:
                        name, stage = g.stages[i]
                        item = self._process(name, stage, item)
                        if item is None:
                            break
                    if item is not None:
                        forward(item)
            except BaseException as exc:  # noqa: BLE001
                self._fail(name, exc)
                self._discard_until_end(inbox)
            finally:
                forward(EOS)

        def sink_loop(j: int) -> None:
            name, sink = g.sinks[j]
            inbox = sink_in[j]
            if declared(sink).background and not run_in_background():
                log.debug("sink '%s': could not lower its thread's priority", name)
            try:
                while True:
                    item = inbox.get(stop=self._abort)
                    if item is EOS:
                        break
                    self._consume(name, sink, item)
            except BaseException as exc:  # noqa: BLE001
                self._fail(name, exc)
                self._discard_until_end(inbox)
            finally:
                try:
                    sink.flush()
                except BaseException as exc:  # noqa: BLE001
                    self._fail(name, exc)

        threads = [threading.Thread(target=source_loop, name=f"src:{g.source[0]}", daemon=True)]
        threads += [threading.Thread(target=stage_loop, args=(k,), daemon=True,
                                     name="stage:" + "+".join(g.stages[i][0] for i in seg)) for k, seg in enumerate(segments)]
        threads += [threading.Thread(target=sink_loop, args=(j,), name=f"sink:{n}", daemon=True) for j, (n, _) in enumerate(g.sinks)]
        for t in threads:
            t.start()
        last_tick = time.monotonic_ns()
        stop_seen_at: float | None = None
        abort_seen_at: float | None = None
        while True:
            alive = [t for t in threads if t.is_alive()]
            if not alive:
                break
            # Wait on a thread that is still running: joining a finished one (the source,
            # once it has ended) returns at once, and this loop would spin holding the GIL
            # while the stages drain, stalling them.
            alive[0].join(timeout=0.05)
            now = time.monotonic()
            if self._stop_source.is_set() and stop_seen_at is None:
                stop_seen_at = now
            if stop_seen_at is not None and now - stop_seen_at > self.opt.drain_timeout_s and not self._abort.is_set():
                log.warning("drain took longer than %.1f s; stopping now", self.opt.drain_timeout_s)
                self._abort.set()
            if self._abort.is_set():
                abort_seen_at = abort_seen_at or now
                # A thread stuck inside a stage call (a driver that never returns) must not
                # hang the process: threads are daemons, we leave after a grace period.
                if now - abort_seen_at > ABORT_GRACE_S:
                    stuck = [t.name for t in threads if t.is_alive()]
                    log.error("threads still busy after stop, abandoned: %s", ", ".join(stuck))
                    break
            if on_tick is not None and time.monotonic_ns() - last_tick >= tick_s * 1e9:
                last_tick = time.monotonic_ns()
                on_tick(self.metrics)
