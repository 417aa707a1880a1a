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
from .stage import Sink, Source, Stage, StageContext, declared, graph_option_problems, run_in_background

log = logging.getLogger("arborseg.runner")

ABORT_GRACE_S = 5.0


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
        problems = graph_option_problems(self.opt.mode, self.opt.policy, self.opt.chain)
        if problems:
            raise ValueError("; ".join(problems))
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
        self.metrics.start_streaming()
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
    def _run_threaded(self, on_tick, tick_s) -> None:
        run = _ThreadedRun(self)
        run.start()
        run.watch(on_tick, tick_s)


class _ThreadedRun:
    """One threaded run of a GraphRunner: a bounded mailbox in front of each chain segment and each
    sink, a thread for the source, each segment and each sink, and the watch the calling thread
    keeps over them (ticks, the drain timeout after a stop, the grace after an abort)."""

    def __init__(self, runner: GraphRunner) -> None:
        self.runner = runner
        self.graph = runner.graph
        self.segments = self._segments()
        self.chain_in, self.sink_in = self._mailboxes()
        runner.metrics.edges = {mb.name: mb for mb in self.chain_in + self.sink_in}
        self.threads: list[threading.Thread] = []
        self._stop_seen_at: float | None = None
        self._abort_seen_at: float | None = None

    # -- edges -----------------------------------------------------------------------
    def _segments(self) -> list[list[int]]:
        """The chain's stages grouped by thread: one thread each ('threads'), or all in one ('one')."""
        n = len(self.graph.stages)
        if not n:
            return []
        return [list(range(n))] if self.runner.opt.chain == "one" else [[i] for i in range(n)]

    def _mailboxes(self) -> tuple[list[Mailbox], list[Mailbox]]:
        """The mailbox in front of each segment, named a->b with b the segment's first stage, and
        in front of each sink, named after the chain's last stage (or the source) and the sink."""
        g, policy, cap = self.graph, self.runner.policy, self.runner.opt.queue_size
        names = [g.source[0]] + [n for n, _ in g.stages]
        chain_in = [Mailbox(f"{names[seg[0]]}->{names[seg[0] + 1]}", cap, policy) for seg in self.segments]
        sink_in = [self._sink_mailbox(f"{names[-1]}->{n}", sink, policy, cap) for n, sink in g.sinks]
        return chain_in, sink_in

    def _sink_mailbox(self, edge: str, sink: Sink, policy: str, capacity: int) -> Mailbox:
        """A sink's own mailbox. Behind a live source (policy 'auto' resolved to 'latest') each sink
        gets the input policy it declares, so a slow sink never holds the chain and a lossless one
        queues on its own; a fast replay stays lossless everywhere, and an explicit graph.policy
        applies to every edge."""
        own = declared(sink).input
        if self.runner.opt.policy == "auto" and policy == "latest" and own is not None:
            return Mailbox(edge, own.capacity, own.policy)
        return Mailbox(edge, capacity, policy)

    def _fan_out(self, item) -> None:
        if item is not EOS:
            self.runner.metrics.chain_done(item.t_capture_ns, time.monotonic_ns())
        for mb in self.sink_in:
            mb.put(item, stop=self.runner._abort)

    def _forward(self, k: int) -> Callable[[object], None]:
        """Where segment ``k``'s output goes (k = -1: the source's): the next segment's mailbox,
        or after the last segment every sink's."""
        if k + 1 < len(self.chain_in):
            nxt = self.chain_in[k + 1]
            return lambda item: nxt.put(item, stop=self.runner._abort)
        return self._fan_out

    # -- threads ---------------------------------------------------------------------
    def _source_loop(self) -> None:
        r = self.runner
        name, source = self.graph.source
        forward = self._forward(-1)
        t0 = time.monotonic_ns()
        n = 0
        try:
            while not r._stop_source.is_set() and not r._limits_reached(n, t0):
                frame = r._read(name, source)
                if frame is None:
                    r.source_ended = True
                    break
                n += 1
                forward(frame)
        except BaseException as exc:  # noqa: BLE001
            r._fail(name, exc)
        finally:
            forward(EOS)

    def _stage_loop(self, k: int) -> None:
        r = self.runner
        inbox, forward = self.chain_in[k], self._forward(k)
        name = self.graph.stages[self.segments[k][0]][0]
        try:
            while True:
                item = inbox.get(stop=r._abort)
                if item is EOS:
                    break
                for i in self.segments[k]:
                    name, stage = self.graph.stages[i]
                    item = r._process(name, stage, item)
                    if item is None:
                        break
                if item is not None:
                    forward(item)
        except BaseException as exc:  # noqa: BLE001
            r._fail(name, exc)
            r._discard_until_end(inbox)
        finally:
            forward(EOS)

    def _sink_loop(self, j: int) -> None:
        r = self.runner
        name, sink = self.graph.sinks[j]
        inbox = self.sink_in[j]
        if declared(sink).background and not run_in_background():
            log.debug("sink '%s': could not lower its thread's priority", name)
        try:
            while True:
                item = inbox.get(stop=r._abort)
                if item is EOS:
                    break
                r._consume(name, sink, item)
        except BaseException as exc:  # noqa: BLE001
            r._fail(name, exc)
            r._discard_until_end(inbox)
        finally:
            try:
                sink.flush()
            except BaseException as exc:  # noqa: BLE001
                r._fail(name, exc)

    def start(self) -> None:
        g = self.graph
        threads = [threading.Thread(target=self._source_loop, name=f"src:{g.source[0]}", daemon=True)]
        threads += [threading.Thread(target=self._stage_loop, args=(k,), daemon=True,
                                     name="stage:" + "+".join(g.stages[i][0] for i in seg))
                    for k, seg in enumerate(self.segments)]
        threads += [threading.Thread(target=self._sink_loop, args=(j,), name=f"sink:{n}", daemon=True)
                    for j, (n, _) in enumerate(g.sinks)]
        self.threads = threads
        for t in threads:
            t.start()

    # -- the calling thread's watch ----------------------------------------------------
    def watch(self, on_tick, tick_s) -> None:
        """Until every thread has ended (or the stuck ones are abandoned), calling ``on_tick``
        every ``tick_s``."""
        last_tick = time.monotonic_ns()
        while True:
            alive = [t for t in self.threads if t.is_alive()]
            if not alive:
                break
            # Wait on a thread that is still running: joining a finished one (the source,
            # once it has ended) returns at once, and this loop would spin holding the GIL
            # while the stages drain, stalling them.
            alive[0].join(timeout=0.05)
            if self._give_up(time.monotonic()):
                break
            if on_tick is not None and time.monotonic_ns() - last_tick >= tick_s * 1e9:
                last_tick = time.monotonic_ns()
                on_tick(self.runner.metrics)

    def _give_up(self, now: float) -> bool:
        """A drain that outlasts the drain timeout after a stop becomes an abort; True once threads
        are still busy a grace period after an abort (they are then left behind)."""
        r = self.runner
        if r._stop_source.is_set() and self._stop_seen_at is None:
            self._stop_seen_at = now
        if (self._stop_seen_at is not None and now - self._stop_seen_at > r.opt.drain_timeout_s
                and not r._abort.is_set()):
            log.warning("drain took longer than %.1f s; stopping now", r.opt.drain_timeout_s)
            r._abort.set()
        if r._abort.is_set():
            self._abort_seen_at = self._abort_seen_at or now
            # A thread stuck inside a stage call (a driver that never returns) must not
            # hang the process: threads are daemons, we leave after a grace period.
            if now - self._abort_seen_at > ABORT_GRACE_S:
                stuck = [t.name for t in self.threads if t.is_alive()]
                log.error("threads still busy after stop, abandoned: %s", ", ".join(stuck))
                return True
        return False
