"""`arborseg sim bench`: render + write time per frame in one process, as one worker runs.

Times every phase of a frame of a real tree along the real spiral: render (GL draw + read-back),
write (PNG encoding and the recording index), and both together; plus the tree build (generation,
mesh, upload, shadow map) once. The full-dataset estimate scales the per-frame median to the
paper's 28,800 frames over 2 workers (assuming two free cores; a loaded machine scales worse).
"""
from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from edge.bench import stats

from .camera import Spiral, camera_intrinsics


def run_bench(species: str = "black_tupelo", size=(512, 424), frames: int = 40, warmup: int = 3) -> dict:
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from edge.recording import RecordingWriter

    from .dataset import write_frame
    from .render import Renderer
    from .scene import build_scene
    from .species import load

    intr = camera_intrinsics("kinect_v2", tuple(size))
    t0 = time.perf_counter()
    sc = build_scene(load(species), 0, 0)
    t_gen = time.perf_counter() - t0
    r = Renderer(intr)
    t0 = time.perf_counter()
    r.set_scene(sc.mesh, sc.lighting, ground_color=sc.ground_color)
    t_upload = time.perf_counter() - t0
    poses = Spiral(frames=720).poses(sc.tree.height)
    pick = np.linspace(0, 719, frames + warmup).astype(int)
    total, render_ms, write_ms = [], [], []
    with tempfile.TemporaryDirectory(prefix="arborseg-sim-bench-") as tmp:
        w = RecordingWriter(tmp, intr, mode="new")
        for i, k in enumerate(pick):
            t = time.perf_counter_ns()
            out = r.render(poses[k])
            t1 = time.perf_counter_ns()
            write_frame(w, _Fixed(out), intr, poses[k], i, "bench")
            t2 = time.perf_counter_ns()
            if i >= warmup:
                render_ms.append((t1 - t) / 1e6)
                write_ms.append((t2 - t1) / 1e6)
                total.append((t2 - t) / 1e6)
        w.close()
        size_bytes = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(tmp) for f in fs)
    r.release()
    res = stats("sim", total, species=species, size=f"{intr.width}x{intr.height}", triangles=sc.mesh.triangles,
                render_median_ms=float(np.median(render_ms)), write_median_ms=float(np.median(write_ms)),
                tree_build_s=round(t_gen + t_upload, 3), bytes_per_frame=int(size_bytes / len(pick)))
    full = 28800 * res["median_ms"] / 1000 / 2 + 40 * (t_gen + t_upload) / 2
    res["full_set_28800_frames_2_workers_h"] = round(full / 3600, 3)
    res["lp_num_threads"] = os.environ.get("LP_NUM_THREADS")
    return res


class _Fixed:
    """A renderer stand-in that hands out one frame already rendered (so write is timed alone)."""

    def __init__(self, out) -> None:
        self.out = out

    def render(self, pose):
        return self.out
