"""`arborseg sim bench`: render + write time per frame in one process, as one worker runs.

Times every phase of a frame of a real tree along the real spiral: render (GL draw + read-back),
write (PNG encoding and the recording index), and both together; plus the tree build (generation,
mesh, upload, shadow map) once. The full-dataset estimate scales the per-frame median to the
paper's 28,800 frames over 2 workers (assuming two free cores; a loaded machine scales worse).
CPU time per frame (all threads of this process) is reported too: on a shared machine the wall
time grows with the other jobs' load, the CPU time much less.
"""
from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from edge.bench import stats

from .camera import Spiral, camera_intrinsics


#: sampled trees timed for ``--species sampled`` (instances 0..N-1 of seed 0, the default pool)
SAMPLED_TREES = 5


def run_bench(species: str = "all", size=(512, 424), frames: int = 10, warmup: int = 2) -> dict:
    """``frames`` frames per species, spread over the whole spiral (1-8 m), each species' own tree;
    ``sampled`` stands for the first ``SAMPLED_TREES`` sampled trees."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from edge.recording import RecordingWriter

    from .dataset import write_frame
    from .render import Renderer
    from .sampling import SAMPLED, Sampling, sample_tree
    from .scene import build_scene
    from .species import load, names_of

    names = []
    for n in names_of(species):
        names += [f"{SAMPLED}_{i:02d}" for i in range(SAMPLED_TREES)] if n == SAMPLED else [n]

    def scene_of(name: str):
        if name.startswith(f"{SAMPLED}_"):
            i = int(name.rsplit("_", 1)[1])
            drawn = sample_tree(Sampling(), 0, i)
            return build_scene(drawn.species, i, 0, look=drawn.look)
        return build_scene(load(name), 0, 0)

    intr = camera_intrinsics("kinect_v2", tuple(size))
    r = Renderer(intr)
    total, render_ms, write_ms, cpu_ms, build_s, tris, per_species = [], [], [], [], [], [], {}
    size_bytes = n_written = 0
    with tempfile.TemporaryDirectory(prefix="arborseg-sim-bench-") as tmp:
        for name in names:
            t0 = time.perf_counter()
            sc = scene_of(name)
            r.set_scene(sc.mesh, sc.lighting, ground_color=sc.ground_color, sky=sc.sky)
            build_s.append(time.perf_counter() - t0)
            tris.append(sc.mesh.triangles)
            poses = Spiral(frames=720).poses(sc.tree.height)
            pick = np.linspace(0, 719, frames + warmup).astype(int)
            w = RecordingWriter(os.path.join(tmp, name), intr, mode="new")
            mine = []
            for i, k in enumerate(pick):
                c = time.process_time_ns()
                t = time.perf_counter_ns()
                out = r.render(poses[k])
                t1 = time.perf_counter_ns()
                write_frame(w, _Fixed(out), intr, poses[k], i, "bench")
                t2 = time.perf_counter_ns()
                c2 = time.process_time_ns()
                if i >= warmup:
                    cpu_ms.append((c2 - c) / 1e6)
                    render_ms.append((t1 - t) / 1e6)
                    write_ms.append((t2 - t1) / 1e6)
                    total.append((t2 - t) / 1e6)
                    mine.append((t2 - t) / 1e6)
            w.close()
            per_species[name] = {"median_ms": round(float(np.median(mine)), 2), "triangles": sc.mesh.triangles}
            n_written += len(pick)
        size_bytes = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(tmp) for f in fs)
    r.release()
    res = stats("sim", total, species=",".join(names), size=f"{intr.width}x{intr.height}",
                triangles_mean=int(np.mean(tris)), render_median_ms=float(np.median(render_ms)),
                write_median_ms=float(np.median(write_ms)), cpu_median_ms=float(np.median(cpu_ms)),
                tree_build_s_mean=round(float(np.mean(build_s)), 3), bytes_per_frame=int(size_bytes / n_written),
                per_species=per_species, load_avg_1min=round(os.getloadavg()[0], 2), cpu_count=os.cpu_count())
    full = 28800 * res["median_ms"] / 1000 / 2 + 40 * float(np.mean(build_s)) / 2
    res["full_set_28800_frames_2_workers_h"] = round(full / 3600, 3)
    res["full_set_disk_gb"] = round(28800 * res["bytes_per_frame"] / 1e9, 2)
    res["lp_num_threads"] = os.environ.get("LP_NUM_THREADS")
    return res


class _Fixed:
    """A renderer stand-in that hands out one frame already rendered (so write is timed alone)."""

    def __init__(self, out) -> None:
        self.out = out

    def render(self, pose):
        return self.out


# The edge bench protocol (add_arguments(p), run(args) -> dict), so `arborseg bench sim` can call this module
# the same way as edge's own benches once it is wired to the sim plug-in.
def add_arguments(p) -> None:
    from .cli import _size

    p.add_argument("--species", default="all", help="'all' (default), a comma-separated list, or 'sampled'")
    p.add_argument("--size", type=_size, default=(512, 424), metavar="WxH")
    p.add_argument("--frames", type=int, default=10, help="frames per species")


def run(args) -> dict:
    return run_bench(args.species, args.size, args.frames)
