"""`arborseg bench mavlink`: hint rates and hint age while the full graph runs.

Analytic-scene frames, paced at --fps like a camera (live, 'latest' edges; rendered
beforehand unless --render-live, as the ray-cast alone is slower than 30 fps here), run
through the threaded runner into the mavlink sink, which sends over UDP loopback to
`arborseg mavlink monitor --json` in its own process. Reported:
- median_ms / p99_ms: OBSTACLE_DISTANCE hint age at send (frame capture -> on the wire);
- fps: the OBSTACLE_DISTANCE rate achieved at the sender (configured: --rate);
- per message kind: rate sent, rate received, age at send; age at receive (same host clock);
- source_read_p50_ms: the source's read() (pacing sleep, + the ray-cast render with
  --render-live): when graph_fps is below --fps the source, not the sink, set the pace;
- the cost of one obstacle hint and one leaf grid (pure functions, same frames), and the
  ratio achieved / configured rate.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading

import numpy as np

from . import free_port, parse_size, stats, timings_ms


def add_arguments(p) -> None:
    p.add_argument("--size", default="256x212", help="frame size WxH (default 256x212, Kinect depth halved)")
    p.add_argument("--fps", type=float, default=30.0, help="camera rate of the scene source (default 30)")
    p.add_argument("--rate", type=float, default=15.0, help="OBSTACLE_DISTANCE rate (default 15 Hz)")
    p.add_argument("--seconds", type=float, default=6.0, help="how long the graph runs (default 6 s)")
    p.add_argument("--render-live", action="store_true",
                   help="ray-cast every frame in the source (on a loaded 2-core machine slower than 30 fps); "
                        "default: render --unique frames first and replay them paced at --fps, like a camera")
    p.add_argument("--unique", type=int, default=16, help="distinct scene frames rendered beforehand (default 16)")
    p.add_argument("--bundle", metavar="DIR", help="put an 'infer' stage with this model bundle (an rgb-only model, "
                   "there is no hha stage in this graph) before the sink, so hints come from predicted labels")


def _rate(ns) -> float | None:
    a = np.asarray(ns, dtype=np.float64)
    if a.size < 2 or a[-1] <= a[0]:
        return None
    return (a.size - 1) / ((a[-1] - a[0]) / 1e9)


def _start_monitor(url: str, duration: float) -> subprocess.Popen:
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "edge.cli.main", "mavlink", "monitor", url, "--json",
                             "--duration", str(duration)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    line = proc.stderr.readline()  # "listening on ..." once the socket is bound (or an error)
    if not line.startswith("listening"):
        proc.kill()
        raise RuntimeError(f"mavlink monitor did not start: {line}{proc.stderr.read()}")
    return proc


def _camera(args, w: int, h: int):
    """The graph's source: the analytic scene paced at --fps like a camera, rendered live or beforehand."""
    from ..stages.scene import AnalyticSceneSource, SceneConfig

    if args.render_live:
        return AnalyticSceneSource(SceneConfig(width=w, height=h, frames=0, fps=args.fps, live=True))
    from .pipeline import MemorySource, make_frames

    src = MemorySource(make_frames(w, h, max(1, args.unique)), count=10**9, fps=args.fps)
    src.live = True  # a camera: 'latest' edges, fresh capture time on every frame
    return src


def _run_graph(args, w: int, h: int):
    """The graph (camera -> [infer] -> mavlink sink) for --seconds, sending to a monitor in its own
    process; (sink, runner summary, what the monitor received by message type)."""
    from ..runner import Graph, GraphOptions, GraphRunner
    from ..stages.mavlink_sink import MavlinkConfig, MavlinkSink

    port = free_port(socket.SOCK_DGRAM)
    mon = _start_monitor(f"udpin:127.0.0.1:{port}", args.seconds + 4.0)
    cfg = MavlinkConfig(url=f"udpout:127.0.0.1:{port}", obstacle_rate_hz=args.rate)
    cfg.validate()
    sink = MavlinkSink(cfg)
    stages = []
    if args.bundle:
        from ..stages.infer import InferConfig, InferenceStage

        stages.append(("infer", InferenceStage(InferConfig(bundle=args.bundle))))
    graph = Graph(source=("scene", _camera(args, w, h)), stages=stages, sinks=[("mavlink", sink)])
    # read the monitor's output while it runs: a full pipe would stall it and fake a late arrival
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(mon.stdout), daemon=True)
    reader.start()
    summary = GraphRunner(graph, GraphOptions(mode="threaded", duration_s=args.seconds)).run()
    try:
        mon.wait(timeout=args.seconds + 30)
    finally:
        if mon.poll() is None:
            mon.kill()
    reader.join(timeout=10)
    received: dict[str, list[dict]] = {}
    for e in (json.loads(x) for x in lines if x.strip()):
        received.setdefault(e["type"], []).append(e)
    return sink, summary, received


def _hint_costs(cfg, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """ms per call of the pure hint maths (one obstacle hint, one leaf grid) on scene frames, in this process."""
    from ..mavlink import leafgrid, obstacle
    from ..stage import StageContext
    from ..stages.scene import AnalyticSceneSource, SceneConfig

    probe = AnalyticSceneSource(SceneConfig(width=w, height=h, frames=8))
    probe.open(StageContext("probe"))
    frames = [probe.read() for _ in range(8)]
    geom = obstacle.sector_geometry(frames[0].intrinsics, cfg.sectors, cfg.mounting_yaw_deg)
    wood = obstacle.WOOD_IDS["tree6"]
    it = iter(range(10**9))

    def one_obstacle():
        f = frames[next(it) % 8]
        d, s = obstacle.sector_distances(f.depth, f.gt_labels, f.intrinsics, geom, wood, tuple(cfg.band))
        obstacle.encode_distances(d, s, 30, 1000)

    def one_grid():
        f = frames[next(it) % 8]
        leafgrid.encode(leafgrid.leaf_grid(f.gt_labels, cfg.grid_cols, cfg.grid_rows, wood, (5,)))

    return timings_ms(one_obstacle, 50), timings_ms(one_grid, 50)


def run(args) -> dict:
    w, h = parse_size(args.size)
    if args.seconds <= 0 or args.fps <= 0 or args.rate <= 0:
        raise ValueError("--seconds, --fps and --rate must be > 0")
    sink, summary, received = _run_graph(args, w, h)
    t_od, t_grid = _hint_costs(sink.cfg, w, h)

    ages = np.asarray(sink.ages_ms["OBSTACLE_DISTANCE"], dtype=np.float64)
    if ages.size == 0:
        raise RuntimeError(f"no OBSTACLE_DISTANCE was sent; sink counters: {summary['stages']['mavlink']['counters']}")
    od_rate = _rate(sink.sent_ns["OBSTACLE_DISTANCE"])
    rx_od = received.get("OBSTACLE_DISTANCE", [])
    rx_age = np.asarray([e["age_ms"] for e in rx_od], dtype=np.float64)
    result = stats("mavlink", ages, fps=od_rate)
    result.update(
        size=f"{w}x{h}", camera_fps=args.fps, seconds=args.seconds,
        frames=summary["frames"], graph_fps=summary["fps"],
        source="scene, rendered live" if args.render_live else f"{args.unique} scene frames replayed at --fps",
        source_read_p50_ms=summary["stages"]["scene"]["p50_ms"],
        infer_p50_ms=summary["stages"]["infer"]["p50_ms"] if args.bundle else None,
        labels="predicted (infer stage)" if args.bundle else "ground truth of the scene",
        obstacle_rate_configured_hz=args.rate, obstacle_rate_ratio=(od_rate or 0.0) / args.rate,
        sent_rate_hz={k: _rate(v) for k, v in sink.sent_ns.items()},
        received={k: len(v) for k, v in received.items()},
        received_obstacle_rate_hz=_rate([e["t_mono_ns"] for e in rx_od]),
        age_at_send_p50_ms={k: (float(np.median(v)) if len(v) else None) for k, v in sink.ages_ms.items()},
        obstacle_age_at_receive_p50_ms=float(np.median(rx_age)) if rx_age.size else None,
        obstacle_age_at_receive_p99_ms=float(np.percentile(rx_age, 99)) if rx_age.size else None,
        rule_violations=sum(len(e["violations"]) for e in rx_od),
        obstacle_hint_compute_p50_ms=float(np.median(t_od)), leaf_grid_compute_p50_ms=float(np.median(t_grid)),
        sink_counters=summary["stages"]["mavlink"]["counters"],
        note="median_ms/p99_ms: OBSTACLE_DISTANCE hint age at send (capture -> sent), fps: its achieved send rate",
    )
    return result
