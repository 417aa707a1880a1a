"""`arborseg bench zenoh`: label frames published at 30 Hz, received in another process.

Latency is publish-to-receive including encode and decode: the frame is stamped just before
the sink's consume() (PNG encode, attachment, put with congestion control DROP), the
receiver process stamps after its PNG decode. Loopback TCP, shared memory off, multicast
scouting off. Baseline in the same run: the raw 8-bit label array (no PNG) over the same
session pair, so median_ms / raw_median_ms is the cost of the compression.
"""
from __future__ import annotations

import dataclasses
import json
import select
import subprocess
import sys
import time

import numpy as np

from . import end_process, free_port, parse_size, stats


def add_arguments(p) -> None:
    p.add_argument("--size", default="512x424", help="frame size WxH (default 512x424)")
    p.add_argument("--frames", type=int, default=150, help="frames per measurement (default 150 = 5 s at 30 Hz)")
    p.add_argument("--fps", type=float, default=30.0, help="publish rate (default 30)")
    p.add_argument("--unique", type=int, default=8, help="distinct scene frames rendered (default 8)")



def _line(proc: subprocess.Popen, timeout: float) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        r, _, _ = select.select([proc.stdout], [], [], 0.1)
        if r:
            line = proc.stdout.readline()
            if not line:
                break
            if line.startswith("{"):
                return json.loads(line)
    proc.kill()
    raise ValueError(f"bench zenoh: the receiver process did not answer within {timeout:.0f} s: "
                     f"{proc.stderr.read()[-2000:]}")


def _paced(n: int, fps: float):
    t0 = time.monotonic()
    for k in range(n):
        delay = t0 + k / fps - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        yield k


def run(args) -> dict:
    from ..stage import StageContext
    from ..zenoh import schema
    from ..zenoh.publisher import ZenohConfig, ZenohPublisherSink
    from .pipeline import make_frames
    from .zenoh_receiver import CAMERA, DONE_KEY, RAW_KEY, ROBOT

    w, h = parse_size(args.size)
    if args.frames < 20:
        raise ValueError(f"--frames: at least 20 (the first 10 are warm-up), got {args.frames}")
    frames = make_frames(w, h, args.unique)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # The receiver is spawned before this process opens zenoh (never fork after zenoh.open).
    recv = subprocess.Popen([sys.executable, "-m", "edge.bench.zenoh_receiver", endpoint], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    sink = ZenohPublisherSink(ZenohConfig(robot=ROBOT, camera=CAMERA, listen=[endpoint], streams=["labels"],
                                          labels_from="gt", model_id="bench"))
    try:
        _line(recv, 30)
        sink.open(StageContext("zenoh"))
        import zenoh

        raw_pub = sink.session.declare_publisher(RAW_KEY, congestion_control=zenoh.CongestionControl.DROP,
                                                 express=True)
        deadline = time.monotonic() + 15
        while not (sink.publishers["labels"].matching_status.matching and raw_pub.matching_status.matching):
            if time.monotonic() > deadline:
                raise ValueError("bench zenoh: the receiver did not subscribe within 15 s")
            time.sleep(0.02)
        time.sleep(0.3)
        png_sizes = []
        t_start = time.monotonic()
        for k in _paced(args.frames, args.fps):
            f = dataclasses.replace(frames[k % len(frames)], seq=k, t_capture_ns=time.monotonic_ns())
            sink.consume(f)
        achieved_fps = args.frames / (time.monotonic() - t_start)
        for f in frames:
            png_sizes.append(len(schema.encode_labels(f.gt_labels, sink.cfg.png_level)))
        for k in _paced(args.frames, args.fps):
            f = frames[k % len(frames)]
            wall = time.time_ns()
            att = schema.Attachment(seq=k, t_capture_ns=wall, width=w, height=h, classes="tree6/v1",
                                    model="bench", stream="raw", t_publish_ns=wall)
            raw_pub.put(f.gt_labels.tobytes(), attachment=att.to_bytes())
        time.sleep(0.5)  # the last samples are in flight
        sink.session.put(DONE_KEY, b"done")
        result = _line(recv, 30)
        raw_pub.undeclare()
    finally:
        sink.close()
        end_process(recv, terminate=False)
    png = np.asarray(result["latency_ms"]["png"][10:])
    raw = np.asarray(result["latency_ms"]["raw"][10:])
    if png.size == 0 or raw.size == 0:
        raise ValueError(f"bench zenoh: nothing received ({result})")
    raw_med = float(np.median(raw))
    return stats(
        "zenoh", png,
        fps=achieved_fps,
        target_fps=args.fps,
        size=f"{w}x{h}",
        frames_sent=args.frames,
        received_png=len(result["latency_ms"]["png"]),
        received_raw=len(result["latency_ms"]["raw"]),
        raw_median_ms=raw_med,
        raw_p99_ms=float(np.percentile(raw, 99)),
        png_over_raw_ratio=float(np.median(png)) / raw_med if raw_med > 0 else None,
        png_bytes_median=int(np.median(png_sizes)),
        raw_bytes=w * h,
        shared_memory=False,
        errors=result["errors"],
        note="median_ms/p99_ms: publish (sink.consume: PNG encode + put) to received and PNG-decoded in another "
        "process, loopback TCP, shared memory off; raw_*: the uncompressed label array over the same link; "
        "first 10 samples of each are warm-up",
    )
