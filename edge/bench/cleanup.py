"""`arborseg bench cleanup`: depth cleanup (default CleanupConfig) on noisy analytic-scene depth.

The baseline is the same steps written straightforwardly with numpy neighbour shifts
(edge.depth.reference.cleanup), measured in the same run. Wall and thread-CPU medians.
"""
from __future__ import annotations

import os

import numpy as np

from . import parse_size, stats, wall_and_cpu_ms


def add_arguments(p) -> None:
    p.add_argument("--size", default="512x424", help="frame size WxH (default 512x424, Kinect v2 depth)")
    p.add_argument("--repeat", type=int, default=30, help="timed runs (default 30)")


def noisy_depth(w: int, h: int) -> np.ndarray:
    from .hha import scene_depth

    _, depth, _, _ = scene_depth(w, h)
    rng = np.random.default_rng(0)
    d = depth * (1 + rng.normal(0, 0.005, depth.shape)).astype(np.float32)
    d[rng.random(d.shape) < 0.02] = np.nan  # dropouts
    return d.astype(np.float32)


def run(args) -> dict:
    import cv2

    from ..depth.cleanup import CleanupConfig, clean_depth
    from ..depth.reference.cleanup import clean_depth_baseline

    cv2.setNumThreads(1)
    w, h = parse_size(args.size)
    d = noisy_depth(w, h)
    cfg = CleanupConfig()
    fast, fast_cpu = wall_and_cpu_ms(lambda: clean_depth(d, cfg), args.repeat)
    med7, med7_cpu = wall_and_cpu_ms(lambda: clean_depth(d, CleanupConfig(median_size=7)),
                                     max(3, args.repeat // 6), warmup=1)
    base, base_cpu = wall_and_cpu_ms(lambda: clean_depth_baseline(d, cfg), max(3, args.repeat // 3), warmup=1)
    a, b = clean_depth(d, cfg), clean_depth_baseline(d, cfg)
    same = float(np.mean((a == b) | (np.isnan(a) & np.isnan(b))))
    return stats("cleanup", fast, size=f"{w}x{h}", threads=1, config=cfg.to_dict(),
                 cpu_median_ms=float(np.median(fast_cpu)),
                 median7x7_median_ms=float(np.median(med7)),
                 median7x7_cpu_median_ms=float(np.median(med7_cpu)),
                 baseline_median_ms=float(np.median(base)),
                 baseline_cpu_median_ms=float(np.median(base_cpu)),
                 speedup_vs_baseline=float(np.median(base) / np.median(fast)),
                 agreement_with_baseline=same,
                 load_average=list(os.getloadavg()))
