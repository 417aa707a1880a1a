"""`arborseg bench hha`: HHA encoding of analytic-scene depth, one thread.

Measured in the same process, on the same frames (wall and thread-CPU medians):
- gupta_full: the exact path, gupta encoding, gravity estimated (the headline median_ms), as
  the stage runs it: compiled numba kernels (when numba is installed; ``backend`` in the
  report says which ran) with a reused workspace;
- gupta_full_fresh: the same without a workspace (as a plain ``hha()`` call);
- gupta_full_numpy: the same encoding on the numpy/cv2 path (the fallback without numba);
- gupta_given / gupta_given_numpy: both paths with gravity given;
- normalized_given: the float32 path with gravity and camera height given (what the live
  graph runs with IMU gravity; the target is at 512x424), and the same encoding on the
  exact float64 path for comparison;
- normalized_estimated: the float32 path estimating gravity itself (subsampled grid);
- baseline_gupta_full / baseline_given: the straightforward implementation
  (edge.depth.reference.hha), for the ratios.
"""
from __future__ import annotations

import math
import os

import numpy as np

from . import parse_size, stats, wall_and_cpu_ms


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

    from ..depth import hha_numba
    from ..depth.hha import hha
    from ..depth.reference.hha import hha_gupta_baseline

    cv2.setNumThreads(1)
    w, h = parse_size(args.size)
    intr, depth, g, cam_h = scene_depth(w, h)
    n, nb = args.repeat, args.baseline_repeat
    compiled = hha_numba.numba_available()
    # first use in this process: compiles, or loads numba's on-disk cache (cache=True)
    warmup_s = hha_numba.warm_up() if compiled else None
    ws = hha_numba.Workspace()
    measured = {
        "gupta_full": wall_and_cpu_ms(lambda: hha(depth, intr, encoding="gupta", workspace=ws), n),
        "gupta_full_fresh": wall_and_cpu_ms(lambda: hha(depth, intr, encoding="gupta"), n),
        "gupta_full_numpy": wall_and_cpu_ms(lambda: hha(depth, intr, encoding="gupta", backend="numpy"), n),
        "gupta_given": wall_and_cpu_ms(lambda: hha(depth, intr, encoding="gupta", gravity=g, workspace=ws), n),
        "gupta_given_numpy": wall_and_cpu_ms(
            lambda: hha(depth, intr, encoding="gupta", gravity=g, backend="numpy"), n),
        "normalized_given": wall_and_cpu_ms(
            lambda: hha(depth, intr, encoding="normalized", gravity=g, camera_height=cam_h), n),
        "ha_given": wall_and_cpu_ms(lambda: hha(depth, intr, encoding="ha", gravity=g), n),
        "normalized_given_exact": wall_and_cpu_ms(
            lambda: hha(depth, intr, encoding="normalized", gravity=g, camera_height=cam_h, exact=True), n),
        "normalized_estimated": wall_and_cpu_ms(
            lambda: hha(depth, intr, encoding="normalized", camera_height=cam_h), n),
        "baseline_gupta_full": wall_and_cpu_ms(lambda: hha_gupta_baseline(depth, intr), nb, warmup=1),
        "baseline_given": wall_and_cpu_ms(lambda: hha_gupta_baseline(depth, intr, gravity=g), nb, warmup=1),
    }
    med = {k: float(np.median(wall)) for k, (wall, _) in measured.items()}
    cpu = {k: float(np.median(c)) for k, (_, c) in measured.items()}
    out = hha(depth, intr, encoding="gupta")
    same = float(np.mean(out == hha_gupta_baseline(depth, intr)))
    same_numpy = float(np.mean(out == hha(depth, intr, encoding="gupta", backend="numpy")))
    extra = {f"{k}_median_ms": v for k, v in med.items() if k != "gupta_full"}
    extra.update({f"{k}_cpu_median_ms": v for k, v in cpu.items()})
    return stats(
        "hha", measured["gupta_full"][0], size=f"{w}x{h}", threads=1,
        cpu_median_ms=cpu["gupta_full"],
        **extra,
        # names of the first version of this bench, kept for scripts that read them
        given_gravity_normalized_median_ms=med["normalized_given"],
        given_gravity_gupta_median_ms=med["gupta_given"],
        backend="numba" if compiled else "numpy",
        numba_warmup_s=warmup_s,
        speedup_vs_baseline=med["baseline_gupta_full"] / med["gupta_full"],
        cpu_speedup_vs_baseline=cpu["baseline_gupta_full"] / cpu["gupta_full"],
        cpu_speedup_vs_numpy=cpu["gupta_full_numpy"] / cpu["gupta_full"],
        speedup_given_vs_baseline=med["baseline_given"] / med["normalized_given"],
        speedup_gupta_given_vs_baseline=med["baseline_given"] / med["gupta_given"],
        agreement_with_baseline=same,
        agreement_with_numpy=same_numpy,
        load_average=list(os.getloadavg()),
        note="median_ms: gupta encoding incl. gravity estimation (exact path, compiled kernels when backend is "
             "numba, reused workspace); *_numpy: the numpy/cv2 fallback; *_cpu_median_ms: this thread's "
             "CPU time; baseline = straightforward box-filter implementation of the reference "
             "(edge.depth.reference.hha), same frames, same run",
    )
