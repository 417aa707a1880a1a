"""The dataset generator: one edge recording per tree, resumable, deterministic, in parallel.

Layout: ``OUT/<species>_<instance:02d>/`` is an edge recording (edge.recording). A tree job
renders the frames its recording does not have yet, in order, so a killed run leaves each
recording with a complete prefix of frames (the writer's index is append-only and crash-safe)
and the rerun continues after it. Frame k of a tree depends only on (seed, species, instance,
k, size, camera) (and, for sampled trees, the pool and spread), never on timing or on which
worker ran it, so the same seed gives identical files. Workers are separate processes (spawn
start method) with one llvmpipe thread each.
"""
from __future__ import annotations

import dataclasses
import fcntl
import json
import math
import multiprocessing as mp
import os
import queue
import sys
import time
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.atomic import atomic_write
from edge.depth.kinect_noise import KinectNoiseConfig
from edge.frame import Frame, Intrinsics
from edge.progress import Progress
from edge.recording import RecordingReader, RecordingWriter

from .camera import Spiral, camera_intrinsics, gravity_in_camera
from .sampling import SAMPLED, Sampling

#: frame period written into the timestamps (the Kinect v2 runs at 30 Hz)
FRAME_NS = 33_333_333
#: wall-clock origin of every generated recording (fixed, so files are reproducible)
WALL_ORIGIN_NS = 1_700_000_000_000_000_000


@dataclass(frozen=True)
class TreeJob:
    species: str  # bundled name or species file path
    instance: int
    seed: int
    frames: int
    size: tuple[int, int]
    camera: str
    out: str
    spiral: Spiral = field(default_factory=Spiral)
    png_level: int = 1
    #: set for a sampled tree (species == "sampled"): its parameters are drawn, not loaded
    sampling: Sampling | None = None

    @property
    def name(self) -> str:
        return f"{Path(self.species).stem}_{self.instance:02d}"

    @property
    def path(self) -> Path:
        return Path(self.out) / self.name


def frames_done(path: Path) -> int:
    """How many frames a tree's recording holds (0 if none yet)."""
    if not (path / "meta.json").exists() or not (path / "frames.jsonl").exists():
        return 0
    return len(RecordingReader(path, skip_bad=True))


def plan_jobs(species: list[str], instances: list[int], frames: int, size: tuple[int, int], camera: str,
              out: str, seed: int, spiral: Spiral | None = None, sampling: Sampling | None = None) -> list[TreeJob]:
    """One job per (species, instance); the species ``sampled`` gives sampled trees (``sampling``)."""
    sp = dataclasses.replace(spiral or Spiral(), frames=frames)
    return [TreeJob(s, i, seed, frames, size, camera, out, sp,
                    sampling=(sampling or Sampling()) if s == SAMPLED else None)
            for s in species for i in instances]


class _TreeLock:
    """An exclusive lock on one tree's recording: two runs must never write the same one."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.mkdir(parents=True, exist_ok=True)
        self.f = open(path / ".lock", "w")
        try:
            fcntl.flock(self.f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.f.close()
            raise RuntimeError(f"{path}: another process is writing this recording") from None

    def release(self) -> None:
        # unlink while still holding the lock, so a finished recording carries no lock file
        (self.path / ".lock").unlink(missing_ok=True)
        fcntl.flock(self.f, fcntl.LOCK_UN)
        self.f.close()


def _clean_partial(path: Path) -> None:
    """Remove temporary files a killed writer left behind (the frame is rendered again)."""
    for d in ("rgb", "depth", "labels", "pred"):
        for p in (path / d).glob(".*.tmp") if (path / d).is_dir() else ():
            p.unlink(missing_ok=True)


def render_tree(job: TreeJob, renderer_for, progress=None, parent_pid: int | None = None) -> dict:
    """Render the frames of ``job`` its recording lacks; return a summary. ``renderer_for(intr)`` gives a Renderer."""
    path = job.path
    done = frames_done(path)
    if done >= job.frames:
        return {"tree": job.name, "rendered": 0, "skipped": done}
    lock = _TreeLock(path)
    try:
        done = frames_done(path)
        _clean_partial(path)
        scene, record = job_scene(job)
        intr = camera_intrinsics(job.camera, job.size)
        poses = job.spiral.poses(tree_height=scene.tree.height)
        meta = tree_meta(job, scene, record)
        writer = RecordingWriter(path, intr, source_id=f"sim:{job.name}", mode="append" if done else "new",
                                 png_level=job.png_level, extra_meta=meta,
                                 producer=meta["producer"])
        renderer = renderer_for(intr)
        renderer.set_scene(scene.mesh, scene.lighting, ground_color=scene.ground_color, sky=scene.sky)
        rendered = 0
        try:
            for k in range(done, job.frames):
                if parent_pid is not None and os.getppid() != parent_pid:
                    break  # the run was killed: stop writing
                write_frame(writer, renderer, intr, poses[k], k, job.name)
                rendered += 1
                if progress is not None:
                    progress(job.name)
        finally:
            writer.close()
        return {"tree": job.name, "rendered": rendered, "skipped": done}
    finally:
        lock.release()


def job_scene(job: TreeJob):
    """(scene, draw record or None) of a job: a preset's tree, or a sampled one with its draws."""
    from .sampling import sample_tree
    from .scene import build_scene
    from .species import load

    if job.sampling is not None:
        drawn = sample_tree(job.sampling, job.seed, job.instance)
        return build_scene(drawn.species, job.instance, job.seed, look=drawn.look), drawn.record
    return build_scene(load(job.species), job.instance, job.seed), None


def tree_meta(job: TreeJob, scene, record: dict | None = None) -> dict:
    """A tree recording's meta.json additions; a sampled tree's ``sampling`` holds every draw and its
    parameter set."""
    meta = {
        "created_wall_ns": 0,  # fixed: the same seed must give the same bytes
        "producer": {"name": "arborseg sim_sources", "version": _version()},
        "species": scene.species.name,
        "species_source": scene.species.source,
        "instance": job.instance,
        "seed": job.seed,
        "scene": scene.describe(),
        "sun": dataclasses.asdict(scene.lighting),
        "sky": dataclasses.asdict(scene.sky),
        "camera": job.camera,
        "trajectory": dataclasses.asdict(job.spiral),
        "noise_defaults": {"model": "kinect_v2 (Fankhauser et al. 2015)", "applied": "on the fly (stored depth is clean)",
                           **dataclasses.asdict(KinectNoiseConfig())},
    }
    if record is not None:
        meta["sampling"] = record
    return meta


def write_frame(writer: RecordingWriter, renderer, intr: Intrinsics, pose: np.ndarray, k: int, name: str) -> dict:
    rgb, depth, labels = renderer.render(pose)
    frame = Frame.create(
        seq=k, source_id=f"sim:{name}", intrinsics=intr, rgb=rgb, depth=depth,
        t_capture_ns=k * FRAME_NS, t_wall_ns=WALL_ORIGIN_NS + k * FRAME_NS,
        gravity=gravity_in_camera(pose), camera_height=float(pose[2, 3]), pose=pose, gt_labels=labels,
    )
    dist = float(math.hypot(pose[0, 3], pose[1, 3]))
    return writer.write(frame, extra={"distance_m": round(dist, 6)})


def _version() -> str:
    from edge import __version__

    return __version__


# -- worker processes -----------------------------------------------------------------------------
class _Worker:
    """Per-process state: the GL context and one renderer per camera size, made on first use."""

    def __init__(self, q) -> None:
        self.q = q
        self.renderers: dict = {}
        self.parent = os.getppid()

    def renderer_for(self, intr: Intrinsics):
        from .render import Renderer

        if intr not in self.renderers:
            self.renderers[intr] = Renderer(intr)
        return self.renderers[intr]


_worker: _Worker | None = None  # the one per worker process (set by the pool initializer)


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent() -> None:
    """Linux: the kernel sends this process SIGTERM when the run that started it dies. A worker of
    a killed run otherwise stops at its next frame and then waits on the pool's queue for good."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return


def _init_worker(q, run_pid: int) -> None:
    global _worker
    _die_with_parent()
    if os.getppid() != run_pid:
        os._exit(1)  # the run died before the signal was armed
    os.environ["LP_NUM_THREADS"] = "1"  # before the first GL context of this process
    _worker = _Worker(q)


def _run_job(job: TreeJob) -> dict:
    w = _worker
    return render_tree(job, w.renderer_for, progress=lambda name: w.q.put(name), parent_pid=w.parent)


def generate(jobs: list[TreeJob], workers: int = 2, show_progress: bool = True, stream=sys.stderr) -> dict:
    """Run the jobs; finished trees and frames are skipped. Returns a summary dict."""
    t0 = time.monotonic()
    todo, skipped_frames = [], 0
    for j in jobs:
        d = frames_done(j.path)
        skipped_frames += min(d, j.frames)
        if d < j.frames:
            todo.append(j)
    total = sum(j.frames for j in jobs)
    bar = Progress(total, initial=skipped_frames, enabled=show_progress, stream=stream, label="sim generate")
    results: list[dict] = []
    if todo:
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        os.environ.setdefault("LP_NUM_THREADS", "1")
        with ProcessPoolExecutor(max_workers=max(1, min(workers, len(todo))), mp_context=ctx,
                                 initializer=_init_worker, initargs=(q, os.getpid())) as pool:
            futures = [pool.submit(_run_job, j) for j in todo]
            pending = set(futures)
            while pending:
                _drain(q, bar)
                finished, pending = wait(pending, timeout=0.2, return_when=FIRST_EXCEPTION)
                for f in finished:
                    exc = f.exception()
                    if exc is not None:
                        for p in pending:
                            p.cancel()
                        bar.close()
                        raise exc
                    results.append(f.result())
            _drain(q, bar)
    bar.close()
    rendered = sum(r["rendered"] for r in results)
    elapsed = time.monotonic() - t0
    return {"trees": len(jobs), "trees_rendered": len(todo), "frames_total": total, "frames_rendered": rendered,
            "frames_skipped": skipped_frames, "elapsed_s": round(elapsed, 3),
            "ms_per_frame": round(1000 * elapsed / rendered, 2) if rendered else None}


def _drain(q, bar) -> None:
    while True:
        try:
            q.get_nowait()
        except queue.Empty:
            return
        bar.update(1)


def write_manifest(out: Path, jobs: list[TreeJob], args: dict) -> None:
    """OUT/dataset.json: what the directory holds and the command's settings (rewritten identically)."""
    out.mkdir(parents=True, exist_ok=True)
    doc = {"format": "arborseg-sim-dataset", "version": 1, "settings": args, "trees": [_tree_entry(j) for j in jobs]}
    atomic_write(out / "dataset.json", json.dumps(doc, indent=2) + "\n")


def _tree_entry(j: TreeJob) -> dict:
    e = {"name": j.name, "species": Path(j.species).stem, "instance": j.instance, "frames": j.frames}
    if j.sampling is not None:
        from .sampling import sample_tree

        r = sample_tree(j.sampling, j.seed, j.instance).record
        e["sampled"] = {"a": r["a"], "b": r["b"], "weight": r["weight"]}
    return e
