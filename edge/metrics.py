"""Metrics the runner keeps for every stage and edge: latency percentiles, fps, drops.

Pure bookkeeping, thread-safe; no stage writes here directly except through
StageContext.count, which the runner routes to the stage's counters.
"""
from __future__ import annotations

import collections
import functools
import threading
import time
from dataclasses import dataclass, field

import numpy as np

# Enough samples for a stable p99 without unbounded growth on a 10-minute soak.
WINDOW = 4096


def percentile_ms(samples_ns: collections.deque[int] | list[int], q: float) -> float | None:
    if not samples_ns:
        return None
    return float(np.percentile(np.fromiter(samples_ns, dtype=np.float64, count=len(samples_ns)), q)) / 1e6


@dataclass
class StageMetrics:
    name: str
    kind: str  # source | stage | sink
    frames: int = 0
    dropped_by_stage: int = 0  # process() returned None
    latency_ns: collections.deque[int] = field(default_factory=lambda: collections.deque(maxlen=WINDOW))
    first_ns: int | None = None
    last_ns: int | None = None
    counters: dict[str, int] = field(default_factory=dict)
    # sinks only: capture -> this sink done
    e2e_ns: collections.deque[int] = field(default_factory=lambda: collections.deque(maxlen=WINDOW))
    # CPU time of the stage's own thread per call: wall time well above it means the stage
    # waited for a core (or the GIL), not that its work got slower
    cpu_ns: collections.deque[int] = field(default_factory=lambda: collections.deque(maxlen=WINDOW))
    # sinks only: where each frame's capture -> done time went (latency_parts), beside e2e_ns
    parts_names: tuple[str, ...] = ()
    parts_ns: collections.deque[tuple[int, ...]] = field(default_factory=lambda: collections.deque(maxlen=WINDOW))

    def record(self, start_ns: int, end_ns: int, cpu_ns: int | None = None) -> None:
        self.frames += 1
        self.latency_ns.append(end_ns - start_ns)
        if cpu_ns is not None:
            self.cpu_ns.append(cpu_ns)
        if self.first_ns is None:
            self.first_ns = end_ns
        self.last_ns = end_ns

    def fps(self) -> float | None:
        if self.frames < 2 or self.first_ns is None or self.last_ns is None or self.last_ns <= self.first_ns:
            return None
        return (self.frames - 1) / ((self.last_ns - self.first_ns) / 1e9)


def latency_parts(frame, chain: list[str], sink_start_ns: int, sink_end_ns: int,
                  sink_cpu_ns: int) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """Split a frame's capture -> sink done time into waits and stage calls (ns).

    For each stage of the chain: ``wait NAME`` (from the end of the step before, the capture
    for the first, to the call's start: queueing and hand-off), ``NAME`` (the call, wall) and
    ``NAME cpu`` (the CPU its thread spent in it; wall far above CPU means the call waited for a
    core or the GIL, CPU far above its median means the work itself got slower). Then the same
    three for the sink. The waits and calls add up to the total.
    """
    vals: list[int] = []
    prev = frame.t_capture_ns
    for n in chain:
        start, end = frame.marks.get(n, (prev, prev))
        vals += [start - prev, end - start, frame.cpu_ns.get(n, 0)]
        prev = end
    vals += [sink_start_ns - prev, sink_end_ns - sink_start_ns, sink_cpu_ns]
    return _part_names(tuple(chain)), tuple(vals)


@functools.lru_cache(maxsize=16)
def _part_names(chain: tuple[str, ...]) -> tuple[str, ...]:
    # the same for every frame of a graph: built once, not per frame and sink
    return tuple(x for n in chain for x in (f"wait {n}", n, f"{n} cpu")) + ("wait sink", "sink", "sink cpu")


def latency_anatomy(names: tuple[str, ...], parts: list[tuple[int, ...]], totals: list[int], slowest: float = 0.01) -> dict:
    """Median of each part over all frames, and its mean over the slowest ``slowest`` share of
    them (at least one frame): what the p99 is made of."""
    a = np.asarray(parts, np.float64) / 1e6
    t = np.asarray(totals, np.float64)
    k = max(1, int(round(len(t) * slowest)))
    worst = np.argsort(t)[-k:]
    return {"parts": list(names), "frames": len(t), "slowest_frames": k,
            "slowest_total_ms": float(t[worst].mean() / 1e6),
            "median_ms": {n: float(v) for n, v in zip(names, np.median(a, axis=0))},
            "slowest_ms": {n: float(v) for n, v in zip(names, a[worst].mean(axis=0))}}


class GraphMetrics:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.stages: dict[str, StageMetrics] = {}
        self.edges: dict[str, object] = {}  # name -> Mailbox (drops read live)
        self.e2e_ns: collections.deque[int] = collections.deque(maxlen=WINDOW)  # capture -> end of stage chain
        # the streaming clock: the runner restarts it once every stage is open, so fps and
        # elapsed_s count streaming time, not the seconds spent loading models and warming up
        self.started_ns = time.monotonic_ns()
        self.open_s: float | None = None
        self.finished_ns: int | None = None
        self.frames_out = 0

    def add_stage(self, name: str, kind: str) -> StageMetrics:
        m = StageMetrics(name=name, kind=kind)
        self.stages[name] = m
        return m

    def counter(self, stage: str):
        m = self.stages[stage]

        def count(key: str, n: int = 1) -> None:
            with self._lock:
                m.counters[key] = m.counters.get(key, 0) + n

        return count

    def chain_done(self, t_capture_ns: int, end_ns: int) -> None:
        """A frame left the last stage (before the fan-out to sinks)."""
        with self._lock:
            self.e2e_ns.append(end_ns - t_capture_ns)
            self.frames_out += 1

    def sink_done(self, sink: str, t_capture_ns: int, end_ns: int,
                  parts: tuple[tuple[str, ...], tuple[int, ...]] | None = None) -> None:
        m = self.stages[sink]
        with self._lock:  # e2e_ns and parts_ns stay aligned, frame for frame
            m.e2e_ns.append(end_ns - t_capture_ns)
            if parts is not None:
                m.parts_names = parts[0]
                m.parts_ns.append(parts[1])

    def drops(self) -> int:
        return sum(getattr(mb, "drops", 0) for mb in self.edges.values())

    def start_streaming(self) -> None:
        """Every stage is open: what came before is open_s, the streaming clock starts now."""
        now = time.monotonic_ns()
        self.open_s = (now - self.started_ns) / 1e9
        self.started_ns = now

    def elapsed_s(self) -> float:
        end = self.finished_ns or time.monotonic_ns()
        return (end - self.started_ns) / 1e9

    def summary(self, anatomy: bool = True) -> dict:
        """anatomy=False leaves out latency_anatomy: a live status line refreshed twice a second
        should not hold the GIL for the ~6 ms per sink it costs over a full window."""
        with self._lock:
            stages = {}
            for name, m in self.stages.items():
                stages[name] = {
                    "kind": m.kind,
                    "frames": m.frames,
                    "dropped_by_stage": m.dropped_by_stage,
                    "p50_ms": percentile_ms(m.latency_ns, 50),
                    "p99_ms": percentile_ms(m.latency_ns, 99),
                    "cpu_p50_ms": percentile_ms(m.cpu_ns, 50),
                    "fps": m.fps(),
                    "counters": dict(m.counters),
                }
                if m.kind == "sink":
                    stages[name]["e2e_p50_ms"] = percentile_ms(m.e2e_ns, 50)
                    stages[name]["e2e_p99_ms"] = percentile_ms(m.e2e_ns, 99)
                    if anatomy and m.parts_ns and len(m.parts_ns) == len(m.e2e_ns):
                        stages[name]["latency_anatomy"] = latency_anatomy(m.parts_names, list(m.parts_ns),
                                                                          list(m.e2e_ns))
            edges = {
                name: {"policy": mb.policy, "capacity": mb.capacity, "drops": mb.drops, "max_depth": mb.max_depth}
                for name, mb in self.edges.items()
            }
            el = self.elapsed_s()
            out = {
                "frames": self.frames_out,
                "elapsed_s": el,
                "open_s": self.open_s,
                "fps": self.frames_out / el if el > 0 else None,
                "drops": sum(e["drops"] for e in edges.values()),
                # why: each is a 'latest' edge that let a newer frame replace an older one
                "drops_by_edge": {n: e["drops"] for n, e in edges.items() if e["drops"]},
                "latency_p50_ms": percentile_ms(self.e2e_ns, 50),
                "latency_p99_ms": percentile_ms(self.e2e_ns, 99),
                "stages": stages,
                "edges": edges,
            }
        out["quality"] = quality(stages)
        return out


def quality(stages: dict) -> dict:
    """Segmentation figures from stage counters: predicted class fractions and live accuracy.

    The inference stage counts pred_px_<class> and, with ground truth, gt_tree_px /
    gt_tree_correct (total accuracy excluding ground and sky, the paper's measure).
    """
    q: dict = {}
    for s in stages.values():
        c = s["counters"]
        px = {k[len("pred_px_"):]: v for k, v in c.items() if k.startswith("pred_px_")}
        total = sum(px.values())
        if total:
            q["class_fractions"] = {k: v / total for k, v in px.items()}
        if c.get("gt_tree_px"):
            q["tree_accuracy"] = c.get("gt_tree_correct", 0) / c["gt_tree_px"]
    return q


def format_table(summary: dict) -> str:
    """The stats table printed at the end of a run."""

    def f(x, fmt="{:.2f}"):
        return "-" if x is None else fmt.format(x)

    rows = [("stage", "kind", "frames", "p50 ms", "p99 ms", "cpu p50 ms", "fps", "notes")]
    for name, s in summary["stages"].items():
        notes = ", ".join(f"{k}={v}" for k, v in sorted(s["counters"].items()))
        if s["dropped_by_stage"]:
            notes = (notes + ", " if notes else "") + f"filtered={s['dropped_by_stage']}"
        rows.append((name, s["kind"], str(s["frames"]), f(s["p50_ms"]), f(s["p99_ms"]), f(s.get("cpu_p50_ms")),
                     f(s["fps"], "{:.1f}"), notes))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    for name, e in summary["edges"].items():
        lines.append(f"edge {name}: policy={e['policy']} capacity={e['capacity']} drops={e['drops']} max_depth={e['max_depth']}")
    slow = [(s.get("e2e_p99_ms") or 0.0, name, s["latency_anatomy"]) for name, s in summary["stages"].items()
            if s.get("latency_anatomy")]
    if slow:
        _, name, an = max(slow)
        lines.append(format_anatomy(name, an))
    q = summary.get("quality") or {}
    if "class_fractions" in q:
        lines.append("predicted classes: " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in q["class_fractions"].items()))
    if "tree_accuracy" in q:
        lines.append(f"accuracy vs ground truth (tree pixels, excluding ground and sky): {q['tree_accuracy']:.3f}")
    lines.append(
        f"total: {summary['frames']} frames in {summary['elapsed_s']:.2f} s = {f(summary['fps'], '{:.1f}')} fps"
        + (f" (after {summary['open_s']:.2f} s opening the stages), " if summary.get("open_s") is not None else ", ") +
        f"capture->chain end p50 {f(summary['latency_p50_ms'])} ms p99 {f(summary['latency_p99_ms'])} ms, "
        f"drops {format_drops(summary)}"
    )
    return "\n".join(lines)


def format_drops(summary: dict) -> str:
    """'0', or the count and where: '41 (newest frame won at synthetic->cleanup 38, infer->zenoh 3)'."""
    by_edge = summary.get("drops_by_edge") or {}
    if not summary["drops"] or not by_edge:
        return str(summary["drops"])
    where = ", ".join(f"{n} {k}" for n, k in sorted(by_edge.items(), key=lambda kv: -kv[1]))
    return f"{summary['drops']} (newest frame won at {where})"


def format_anatomy(sink: str, an: dict) -> str:
    """One line: where the slowest frames' time went (wall, with CPU in brackets)."""
    med, slow = an["median_ms"], an["slowest_ms"]
    bits = []
    for n in an["parts"]:
        if n.endswith(" cpu"):
            continue
        text = f"{n} {slow[n]:.1f} ({med[n]:.1f})"
        if f"{n} cpu" in slow:
            text += f" cpu {slow[n + ' cpu']:.1f} ({med[n + ' cpu']:.1f})"
        bits.append(text)
    return (f"slowest {an['slowest_frames']} of {an['frames']} frames at {sink}, capture->done "
            f"{an['slowest_total_ms']:.1f} ms, ms (median in brackets): " + ", ".join(bits))
