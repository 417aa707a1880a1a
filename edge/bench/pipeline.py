"""`arborseg bench pipeline`: frames through the runner.

Two measurements in one process:
1. runner overhead: frames already in memory, paced so the mailboxes stay short, through
   three pass-through stages into a null sink; overhead per frame = capture-to-chain-end
   time minus the time spent inside the source and the stages (i.e. mailbox hand-offs,
   thread wake-ups, bookkeeping);
2. replay -> recorder: a recording of analytic-scene frames replayed as fast as possible
   into the recorder sink (PNG decode + encode + writes), threaded.
"""
from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from . import parse_size


class MemorySource:
    ROLE = "source"
    live = False

    def __init__(self, frames, count: int, fps: float = 0.0) -> None:
        self.frames, self.count, self.fps = frames, count, fps

    def open(self, ctx) -> None:
        self.k = 0
        self.t0 = time.monotonic()

    def read(self):
        from ..frame import Frame

        if self.k >= self.count:
            return None
        if self.fps:
            delay = self.t0 + self.k / self.fps - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        f = self.frames[self.k % len(self.frames)]
        out = Frame.create(seq=self.k, source_id="memory", intrinsics=f.intrinsics, rgb=f.rgb, depth=f.depth,
                           gt_labels=f.gt_labels, gravity=f.gravity)
        self.k += 1
        return out

    def close(self) -> None:
        pass


class PassThrough:
    ROLE = "stage"

    def open(self, ctx) -> None:
        pass

    def process(self, frame):
        return frame

    def close(self) -> None:
        pass


def add_arguments(p) -> None:
    p.add_argument("--size", default="512x424", help="frame size WxH (default 512x424)")
    p.add_argument("--frames", type=int, default=300, help="frames per runner measurement (default 300)")
    p.add_argument("--unique", type=int, default=8, help="distinct scene frames rendered (default 8)")
    p.add_argument("--bundle", default="models/default",
                   help="model bundle for the whole-graph measurement (default models/default; 'none' skips it)")
    p.add_argument("--fps", type=float, default=30.0, help="camera rate of the whole-graph measurement (default 30)")
    p.add_argument("--seconds", type=float, default=20.0, help="length of the whole-graph measurement (default 20)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads of the infer stage (default 1)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE", dest="overrides",
                   help="override the shipped config of the whole-graph measurement (e.g. graph.queue_size=2)")
    p.add_argument("--host-seconds", type=float, default=3.0,
                   help="before the whole graph, time the host's own tail for this long per phase "
                        "(`arborseg bench host`; default 3, 0 skips it)")
    p.add_argument("--baseline-onnx", metavar="FILE",
                   help="the paper's SegNet + HHA-net as ONNX (python -m training.paper_onnx FILE) to time in this run")


def make_frames(w: int, h: int, n: int):
    from ..stages.scene import AnalyticSceneSource, SceneConfig
    from ..stage import StageContext

    src = AnalyticSceneSource(SceneConfig(width=w, height=h, frames=n))
    src.open(StageContext("scene"))
    return [src.read() for _ in range(n)]


def overhead(frames, count: int, mode: str) -> dict:
    from ..runner import Graph, GraphOptions, GraphRunner
    from ..stages.null import NullSink

    names = ["a", "b", "c"]
    g = Graph(source=("memory", MemorySource(frames, count, fps=200.0 if mode == "threaded" else 0.0)),
              stages=[(n, PassThrough()) for n in names], sinks=[("null", NullSink())])
    r = GraphRunner(g, GraphOptions(mode=mode))
    per_frame: list[float] = []
    # The sink sees each frame's marks: (start, end) of the source read and every stage.
    sink = g.sinks[0][1]
    consume = sink.consume

    def consume_and_measure(frame):
        t_end = max(e for _, e in frame.marks.values())
        inside = sum(e - s for s, e in frame.marks.values())
        start = frame.marks["memory"][0]
        per_frame.append((t_end - start - inside) / 1e6)
        consume(frame)

    sink.consume = consume_and_measure
    r.run()
    a = np.asarray(per_frame[5:])
    hops = len(names) + 1
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "per_hop_ms": float(np.median(a)) / hops}


def run(args) -> dict:
    from ..recording import RecordingWriter
    from ..runner import Graph, GraphOptions, GraphRunner
    from ..stages.recorded import RecordedConfig, RecordedSource
    from ..stages.recorder import RecorderConfig, RecorderSink

    w, h = parse_size(args.size)
    frames = make_frames(w, h, args.unique)
    ov_t = overhead(frames, args.frames, "threaded")
    ov_s = overhead(frames, args.frames, "sequential")
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "in"
        with RecordingWriter(rec, frames[0].intrinsics) as wr:
            for i in range(args.frames):
                # rising seq numbers, as a real recording has
                wr.write(dataclasses.replace(frames[i % len(frames)], seq=i))
        g = Graph(source=("recorded", RecordedSource(RecordedConfig(path=str(rec)))), stages=[],
                  sinks=[("recorder", RecorderSink(RecorderConfig(out=str(Path(tmp) / "out"))))])
        s = GraphRunner(g, GraphOptions(mode="threaded")).run()
    rec_sink = s["stages"]["recorder"]
    src = s["stages"]["recorded"]
    result = dict(
        name="pipeline",
        size=f"{w}x{h}",
        frames=s["frames"],
        median_ms=rec_sink["e2e_p50_ms"],
        p99_ms=rec_sink["e2e_p99_ms"],
        fps=s["fps"],
        replay_read_p50_ms=src["p50_ms"],
        recorder_write_p50_ms=rec_sink["p50_ms"],
        runner_overhead_threaded_median_ms=ov_t["median_ms"],
        runner_overhead_threaded_p99_ms=ov_t["p99_ms"],
        runner_overhead_per_hop_ms=ov_t["per_hop_ms"],
        runner_overhead_sequential_median_ms=ov_s["median_ms"],
        note="median_ms/p99_ms: capture->recorder-done latency of replay->recorder (queueing included); "
        "runner_overhead_*: per frame, source->3 pass-through stages->sink, time outside stage code",
    )
    if args.bundle != "none" and Path(args.bundle).exists():
        if args.host_seconds > 0:
            # the graph's p99 read against the host's, measured minutes apart at most
            result["host"] = host_tail(args.host_seconds)
        with tempfile.TemporaryDirectory() as tmp:
            g = full_graph(frames, args.bundle, args.fps, args.seconds, args.threads, Path(tmp), args.overrides)
        zen, inf = g["stages"]["zenoh"], g["stages"]["infer"]
        result["replay_recorder"] = {k: result[k] for k in ("median_ms", "p99_ms", "fps")}
        result.update(
            graph="camera -> cleanup -> hha -> infer -> zenoh + mavlink + overlay",
            bundle=args.bundle,
            camera_fps=args.fps,
            # the headline figures are now the whole graph's: capture -> published over zenoh
            median_ms=zen["e2e_p50_ms"], p99_ms=zen["e2e_p99_ms"], fps=zen["fps"],
            note="median_ms/p99_ms/fps: the whole graph's, capture -> published over zenoh; replay_recorder: "
            "the same of replay->recorder alone; runner_overhead_*: per frame, source->3 pass-through "
            "stages->sink, time outside stage code",
            frames_published=zen["frames"], drops=g["drops"],
            # where the capture -> published time of the median and of the slowest 1 % went
            latency_anatomy=zen.get("latency_anatomy"),
            stage_p50_ms={n: s["p50_ms"] for n, s in g["stages"].items()},
            stage_p99_ms={n: s["p99_ms"] for n, s in g["stages"].items()},
            stage_cpu_p50_ms={n: s["cpu_p50_ms"] for n, s in g["stages"].items() if s["cpu_p50_ms"] is not None},
            infer_threads=args.threads,
            graph_options=g["graph_options"],
            overrides=args.overrides,
        )
        if args.baseline_onnx:
            base = paper_baseline(args.baseline_onnx, (w, h))
            result["paper_segnet_hha_ms"] = base["median_ms"]
            result["ratio_paper_to_our_infer"] = base["median_ms"] / inf["p50_ms"]
            result["ratio_paper_to_our_frame_period"] = base["median_ms"] * (zen["fps"] or 0) / 1000.0
    return result


def host_tail(seconds: float) -> dict:
    """`arborseg bench host`'s two phases, p99 / median of fixed work alone and with the other
    cores busy (edge.bench.host)."""
    from .host import measure

    m = measure(seconds)
    return {phase: {k: m[phase][k] for k in ("n", "wall_median_ms", "wall_p99_ms", "tail_ratio")}
            for phase in ("alone", "others_busy")}


# -- the whole graph with a model bundle --------------------------------------------------------
def _free_port(kind=None) -> int:
    import socket

    with socket.socket(socket.AF_INET, kind or socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def full_graph(frames, bundle: str, fps: float, seconds: float, threads: int, tmp: Path,
               overrides: list[str] | None = None) -> dict:
    """The shipped graph (edge/default.toml: cleanup -> hha -> infer -> zenoh + mavlink +
    overlay, its graph options included) with only the source swapped for a camera paced at
    ``fps``, as replay swaps only the source. The recorder sink is left out (a benchmark
    should not fill the disk).

    A ground station (`arborseg subscribe`) runs in another process so the zenoh sink really
    encodes and sends every stream; MAVLink goes to a UDP port on loopback.
    """
    import dataclasses
    import os
    import socket
    import subprocess
    import sys

    from ..config import instantiate, load_config
    from ..runner import Graph, GraphOptions, GraphRunner

    port = _free_port()
    cfg = load_config(None, [
        f'zenoh.listen=["tcp/127.0.0.1:{port}"]', 'zenoh.model_id="bench"',
        f'mavlink.url="udpout:127.0.0.1:{_free_port(socket.SOCK_DGRAM)}"',
        f'overlay.out="{tmp / "overlay"}"', 'graph.sinks=["zenoh", "mavlink", "overlay"]',
        f'hha.bundle="{bundle}"', f'infer.bundle="{bundle}"', f"infer.threads={threads}",
    ] + list(overrides or []))
    shipped = instantiate(cfg)
    src = MemorySource(frames, int(fps * seconds), fps=fps)
    src.live = True
    g = Graph(source=("camera", src), stages=shipped.stages, sinks=shipped.sinks)
    gc = cfg.graph
    opts = GraphOptions(mode=gc.mode, policy=gc.policy, queue_size=gc.queue_size, drain_timeout_s=gc.drain_timeout_s)
    # The ground station stands in for a machine on the other end of the radio link: on the
    # 2 cores it shares here it runs at the lowest priority, taking spare CPU, not the graph's.
    sub = subprocess.Popen([sys.executable, "-m", "edge.cli.main", "subscribe", "--connect", f"tcp/127.0.0.1:{port}",
                            "--duration", str(seconds + 20), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           preexec_fn=lambda: os.nice(19))
    try:
        runner = GraphRunner(g, opts)
        # The subscriber connects within ~0.5 s of open(); the few frames before that go unencoded
        # (nobody listens), a negligible share of a 20 s run.
        summary = runner.run()
    finally:
        sub.terminate()
        try:
            sub.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            sub.kill()
    summary["graph_options"] = dict(dataclasses.asdict(opts), policy=runner.policy)  # auto resolved: live -> latest
    return summary


def paper_baseline(onnx_path: str, size: tuple[int, int], repeat: int = 5) -> dict:
    """Time the paper's SegNet + HHA-net (exported ONNX, any weights) in onnxruntime, 2 threads."""
    from ..infer.session import create_session
    from . import timings_ms

    sess, _ = create_session(Path(onnx_path), ["CPUExecutionProvider"], threads=2)
    w, h = size
    feeds = {}
    for i in sess.get_inputs():
        shape = [d if isinstance(d, int) else {2: h, 3: w}.get(k, 1) for k, d in enumerate(i.shape)]
        feeds[i.name] = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    t = timings_ms(lambda: sess.run(None, feeds), repeat=repeat, warmup=1)
    return {"median_ms": float(np.median(t)), "n": int(t.size), "input_shape": [int(x) for x in feeds[next(iter(feeds))].shape]}
