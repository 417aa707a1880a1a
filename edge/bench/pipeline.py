"""`arborseg bench pipeline`: the main job, measured as `make demo` runs it.

Headline (median_ms, p99_ms, fps): **the shipped graph** (edge/default.toml, the synthetic replay
of data/demo looped at capture pace, cleanup -> hha -> infer -> zenoh + mavlink + overlay +
recorder) with only its outputs redirected: zenoh to a free port with a ground station
(`arborseg subscribe`) in another process, MAVLink to an independent listener (`arborseg mavlink
monitor`, which checks ArduPilot's rules and the age of every OBSTACLE_DISTANCE it receives),
overlay and recorder into a temporary folder. With ``--hog-seconds`` the same graph runs again
beside a CPU hog pinned to one core.

Beside it, labelled as lighter graphs and never the headline:
- ``memory_camera``: the same stages fed by frames already in memory (no replay decode, no Kinect
  noise, no recorder);
- runner overhead: frames through three pass-through stages into a null sink, time outside
  stage code; replay -> recorder: PNG decode + encode + writes alone.
"""
from __future__ import annotations

import dataclasses
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from . import end_process, free_port, parse_size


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
    p.add_argument("--seconds", type=float, default=20.0,
                   help="length of the main-graph measurement (default 20)")
    p.add_argument("--hog-seconds", type=float, default=0.0,
                   help="then run the main graph this long beside a CPU hog pinned to core 0 (default 0: skip)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE", dest="overrides",
                   help="override the shipped config of the graph measurements (e.g. graph.queue_size=2)")
    p.add_argument("--memory-seconds", type=float, default=10.0,
                   help="length of the lighter in-memory-camera measurement (default 10; 0 skips it)")
    p.add_argument("--size", default="256x212", help="frame size WxH of the lighter measurements (default 256x212)")
    p.add_argument("--frames", type=int, default=300, help="frames per runner-overhead measurement (default 300)")
    p.add_argument("--unique", type=int, default=8, help="distinct scene frames rendered (default 8)")
    p.add_argument("--fps", type=float, default=30.0, help="camera rate of the in-memory camera (default 30)")
    p.add_argument("--host-seconds", type=float, default=3.0,
                   help="before the graphs, time the host's own tail for this long per phase "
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

    if args.seconds <= 0:
        raise ValueError("--seconds must be > 0")
    result: dict = {"name": "pipeline"}
    if args.host_seconds > 0:
        # the graph's p99 read against the host's, measured minutes apart at most
        result["host"] = host_tail(args.host_seconds)
    main = main_graph(args.seconds, args.overrides)
    result.update(
        graph="shipped (edge/default.toml as make demo runs it): synthetic replay -> cleanup -> hha -> infer -> "
              "zenoh + mavlink + overlay + recorder",
        median_ms=main["capture_to_publish_p50_ms"], p99_ms=main["capture_to_publish_p99_ms"],
        fps=main["published_fps"], frames=main["frames_published"], main_graph=main,
        note="median_ms/p99_ms/fps: the shipped graph's capture -> published over zenoh and its publish rate; "
             "memory_camera, runner_overhead_*, replay_recorder: lighter graphs, for comparison only",
    )
    if args.hog_seconds > 0:
        result["contention"] = main_graph(args.hog_seconds, args.overrides, hog_core=0)
    w, h = parse_size(args.size)
    frames = make_frames(w, h, args.unique)
    if args.memory_seconds > 0:
        with tempfile.TemporaryDirectory() as tmp:
            g = full_graph(frames, args.fps, args.memory_seconds, Path(tmp), args.overrides)
        zen, inf = g["stages"]["zenoh"], g["stages"]["infer"]
        result["memory_camera"] = dict(
            graph="lighter: frames in memory paced at --fps -> cleanup -> hha -> infer -> zenoh + mavlink + overlay "
                  "(no replay decode, no Kinect noise, no recorder)",
            camera_fps=args.fps, median_ms=zen["e2e_p50_ms"], p99_ms=zen["e2e_p99_ms"], fps=zen["fps"],
            frames_published=zen["frames"], drops=g["drops"], drops_by_edge=g.get("drops_by_edge", {}),
            stage_cpu_p50_ms={n: s["cpu_p50_ms"] for n, s in g["stages"].items() if s["cpu_p50_ms"] is not None},
            infer_p50_ms=inf["p50_ms"])
        if args.baseline_onnx:
            base = paper_baseline(args.baseline_onnx, (w, h))
            result["paper_segnet_hha_ms"] = base["median_ms"]
            result["ratio_paper_to_our_infer"] = base["median_ms"] / inf["p50_ms"]
            result["ratio_paper_to_our_frame_period"] = base["median_ms"] * (result["fps"] or 0) / 1000.0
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
    result.update(
        size=f"{w}x{h}",
        replay_recorder={"frames": s["frames"], "median_ms": rec_sink["e2e_p50_ms"], "p99_ms": rec_sink["e2e_p99_ms"],
                         "fps": s["fps"], "replay_read_p50_ms": s["stages"]["recorded"]["p50_ms"],
                         "recorder_write_p50_ms": rec_sink["p50_ms"]},
        runner_overhead_threaded_median_ms=ov_t["median_ms"],
        runner_overhead_threaded_p99_ms=ov_t["p99_ms"],
        runner_overhead_per_hop_ms=ov_t["per_hop_ms"],
        runner_overhead_sequential_median_ms=ov_s["median_ms"],
    )
    return result


def main_graph(seconds: float, overrides: list[str] | None = None, hog_core: int | None = None) -> dict:
    """The shipped graph, as `make demo` runs it, for ``seconds``; see the module docstring.
    ``hog_core``: keep that core busy with another process for the whole run."""
    import contextlib
    import json
    import threading

    from ..config import instantiate, load_config
    from ..runner import GraphOptions, GraphRunner
    from .host import CpuHog
    from .mavlink import _start_monitor

    port, udp = free_port(), free_port(socket.SOCK_DGRAM)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_config(None, [
            "synthetic.loop=true", f'zenoh.listen=["tcp/127.0.0.1:{port}"]', 'zenoh.model_id="bench"',
            f'mavlink.url="udpout:127.0.0.1:{udp}"', f'overlay.out="{tmp}/overlay"',
            f'recorder.out="{tmp}/recording"'] + list(overrides or []))
        mon = _start_monitor(f"udpin:127.0.0.1:{udp}", seconds + 8.0)
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(mon.stdout), daemon=True)
        reader.start()
        sub = _ground_station(port, seconds + 20)
        hog = CpuHog(seconds + 5.0, hog_core) if hog_core is not None else contextlib.nullcontext()
        try:
            with hog:
                runner = GraphRunner(instantiate(cfg), GraphOptions.from_config(cfg.graph, duration_s=seconds))
                graph_cpu = _cpu_seconds(resource.RUSAGE_SELF)
                summary = runner.run()
                graph_cpu = _cpu_seconds(resource.RUSAGE_SELF) - graph_cpu
                hog_ran = hog.running() if hog_core is not None else None
            listeners_cpu = _cpu_seconds(resource.RUSAGE_CHILDREN)  # the hog, if any, is reaped by now
        finally:
            end_process(sub)
            try:
                mon.wait(timeout=seconds + 30)
            except subprocess.TimeoutExpired:
                mon.kill()
            reader.join(timeout=10)
        listeners_cpu = _cpu_seconds(resource.RUSAGE_CHILDREN) - listeners_cpu
        index = Path(tmp) / "recording" / "frames.jsonl"
        recorded = index.read_bytes().count(b"\n") if index.exists() else 0
    rx = [e for e in (json.loads(x) for x in lines if x.strip().startswith("{")) if e.get("type") == "OBSTACLE_DISTANCE"]
    # the listener's first and last receive times bound the rate; the graph ran `seconds`
    ages = np.asarray([e["age_ms"] for e in rx], dtype=np.float64)
    t = np.asarray([e["t_mono_ns"] for e in rx], dtype=np.float64)
    zen, mav, rec = summary["stages"]["zenoh"], summary["stages"]["mavlink"], summary["stages"]["recorder"]
    el = summary["elapsed_s"]
    return dict(
        seconds=seconds, hog_core=hog_core, hog_ran_throughout=hog_ran,
        published_fps=zen["frames"] / el if el else None, frames_published=zen["frames"],
        capture_to_publish_p50_ms=zen["e2e_p50_ms"], capture_to_publish_p99_ms=zen["e2e_p99_ms"],
        chain_frames=summary["frames"], chain_latency_p50_ms=summary["latency_p50_ms"],
        chain_latency_p99_ms=summary["latency_p99_ms"],
        source_frames=summary["stages"]["synthetic"]["frames"],
        drops=summary["drops"], drops_by_edge=summary.get("drops_by_edge", {}),
        recorder_frames=rec["frames"], recorded_on_disk=recorded,
        obstacle_distance_received=len(rx),
        obstacle_distance_rx_hz=(len(rx) / seconds) if rx else 0.0,
        obstacle_distance_rx_rate_between_first_and_last_hz=((len(rx) - 1) / ((t[-1] - t[0]) / 1e9)) if len(rx) > 1 else None,
        hint_age_p50_ms=float(np.median(ages)) if ages.size else None,
        hint_age_p99_ms=float(np.percentile(ages, 99)) if ages.size else None,
        hint_age_max_ms=float(ages.max()) if ages.size else None,
        rule_violations=sum(len(e.get("violations", [])) for e in rx),
        mavlink_counters={k: v for k, v in mav["counters"].items()},
        tree_accuracy=summary["quality"].get("tree_accuracy"),
        stage_cpu_p50_ms={n: s["cpu_p50_ms"] for n, s in summary["stages"].items() if s["cpu_p50_ms"] is not None},
        stage_p50_ms={n: s["p50_ms"] for n, s in summary["stages"].items()},
        edges=summary["edges"],
        # every thread of the graph's process (network workers, zenoh's, the sinks') per frame through the
        # chain: what the graph costs, whatever the host's speed did to its frame rate
        graph_cpu_ms_per_frame=1000.0 * graph_cpu / summary["frames"] if summary["frames"] else None,
        graph_cpu_cores=graph_cpu / el if el else None,
        listeners_cpu_cores=listeners_cpu / el if el else None,
    )


def _cpu_seconds(who: int) -> float:
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def _ground_station(port: int, seconds: float, ready_s: float = 60.0) -> subprocess.Popen:
    """`arborseg subscribe` in another process, standing in for a machine on the other end of the
    radio link: at the lowest priority it takes spare CPU, not the graph's. Returns once it is
    running (its first status line), so that the graph publishes to a subscriber from the start:
    without one the zenoh sink encodes nothing and the graph would look cheaper than it is."""
    import select

    proc = subprocess.Popen([sys.executable, "-m", "edge.cli.main", "subscribe", "--connect",
                             f"tcp/127.0.0.1:{port}", "--duration", str(seconds + ready_s), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=lambda: os.nice(19))
    ready, _, _ = select.select([proc.stderr], [], [], ready_s)
    if not ready or proc.poll() is not None:
        out, err = end_process(proc)
        raise RuntimeError(f"ground station (arborseg subscribe) did not start within {ready_s:.0f} s: "
                           f"{err.decode(errors='replace')[-500:]}")
    return proc


def host_tail(seconds: float) -> dict:
    """`arborseg bench host`'s two phases, p99 / median of fixed work alone and with the other
    cores busy (edge.bench.host)."""
    from .host import measure

    m = measure(seconds)
    return {phase: {k: m[phase][k] for k in ("n", "wall_median_ms", "wall_p99_ms", "tail_ratio")}
            for phase in ("alone", "others_busy")}


# -- the whole graph with a model bundle --------------------------------------------------------
def full_graph(frames, fps: float, seconds: float, tmp: Path, overrides: list[str] | None = None) -> dict:
    """A lighter graph for comparison: the shipped stages and sinks less the recorder, fed by frames
    already in memory and paced at ``fps`` (no replay decode, no Kinect noise)."""
    from ..config import instantiate, load_config
    from ..runner import Graph, GraphOptions, GraphRunner

    port = free_port()
    cfg = load_config(None, [
        f'zenoh.listen=["tcp/127.0.0.1:{port}"]', 'zenoh.model_id="bench"',
        f'mavlink.url="udpout:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"',
        f'overlay.out="{tmp / "overlay"}"', 'graph.sinks=["zenoh", "mavlink", "overlay"]',
    ] + list(overrides or []))
    shipped = instantiate(cfg)
    src = MemorySource(frames, int(fps * seconds), fps=fps)
    src.live = True
    g = Graph(source=("camera", src), stages=shipped.stages, sinks=shipped.sinks)
    sub = _ground_station(port, seconds + 20)
    try:
        summary = GraphRunner(g, GraphOptions.from_config(cfg.graph)).run()
    finally:
        end_process(sub)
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
