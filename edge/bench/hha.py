"""`arborseg bench hha`: HHA encoding of analytic-scene depth, one thread.

Measured in the same process, on the same frames:
- gupta_full: the fast path, gupta encoding, gravity estimated (the headline median_ms);
- given_gravity_normalized: the fast path with gravity given (what inference and training use);
- baseline_gupta_full: the straightforward implementation (edge.depth.hha_baseline), for the ratio.
"""
from __future__ import annotations

import math

import numpy as np

from . import parse_size, stats, timings_ms


def add_arguments(p) -> None:
    p.add_argument("--size", default="640x480", help="frame size WxH (default 640x480)")
    p.add_argument("--repeat", type=int, default=15, help="timed runs per measurement (default 15)")
    p.add_argument("--baseline-repeat", type=int, default=5, help="timed runs of the baseline (default 5)")


def scene_depth(w: int, h: int, pitch_deg: float = 12.0):
    from ..frame import Intrinsics
    from ..synthetic import camera_pose, gravity_in_camera, render

    f = (w / 2) / math.tan(math.radians(70.6) / 2)
    intr = Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2, w, h)
    pose = camera_pose(4.0, 0.7, 1.6, pitch=math.radians(pitch_deg))
    _, depth, _ = render(intr, pose)
    return intr, depth, gravity_in_camera(pose), float(pose[2, 3])


def run(args) -> dict:
    import cv2

    from ..depth.hha import hha
    from ..depth.hha_baseline import hha_gupta_baseline

    cv2.setNumThreads(1)
    w, h = parse_size(args.size)
    intr, depth, g, cam_h = scene_depth(w, h)
    full = timings_ms(lambda: hha(depth, intr, encoding="gupta"), args.repeat)
    given = timings_ms(lambda: hha(depth, intr, encoding="normalized", gravity=g, camera_height=cam_h), args.repeat)
    given_gupta = timings_ms(lambda: hha(depth, intr, encoding="gupta", gravity=g), args.repeat)
    base = timings_ms(lambda: hha_gupta_baseline(depth, intr), args.baseline_repeat, warmup=1)
    same = float(np.mean(hha(depth, intr, encoding="gupta") == hha_gupta_baseline(depth, intr)))
    return stats(
        "hha", full, size=f"{w}x{h}", threads=1,
        given_gravity_normalized_median_ms=float(np.median(given)),
        given_gravity_gupta_median_ms=float(np.median(given_gupta)),
        baseline_gupta_full_median_ms=float(np.median(base)),
        speedup_vs_baseline=float(np.median(base) / np.median(full)),
        agreement_with_baseline=same,
        note="median_ms: gupta encoding incl. gravity estimation; baseline = straightforward "
             "box-filter implementation of the reference (edge.depth.hha_baseline), same frames, same run",
    )
