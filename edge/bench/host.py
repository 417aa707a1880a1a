"""`arborseg bench host`: how steady this machine runs a fixed piece of work.

The graph's p99 latency is only as good as the host's tail: a companion computer with
dedicated cores runs the same numpy work in the same time every frame; a shared VM does
not, and the guest cannot see why (no steal time is reported). This bench times one fixed
workload (element-wise passes over a 512x424 float32 frame, ~2 ms) on one thread, first
with the machine otherwise as it is ("alone"), then while other processes keep the other
cores busy ("others busy", one process per remaining core sorting 8 MB with numpy). Per
call it keeps the wall time and the thread's CPU time: when the CPU time of the same work
inflates, the core itself ran slower (host contention), not our scheduling.

Headline figures (median_ms, p99_ms, fps) are the "others busy" wall times, the case a
loaded graph meets; tail_ratio = p99 / median.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np

# the other cores' load: numpy sorting 8 MB over and over, memory traffic like that of the
# graph's other stages rather than a spinner that stays in its core's cache
SPIN = ("import time, numpy as np\nx = np.random.default_rng(0).random(1 << 20)\nt = time.monotonic() + {s}\n"
        "while time.monotonic() < t:\n    np.sort(x)\n")


class CpuHog:
    """A bounded CPU hog pinned to one core: the SPIN load in its own process for ``seconds``
    (also stopped on leaving the ``with`` block), the contention a companion computer sees when
    another job (SLAM, a logger) shares it."""

    def __init__(self, seconds: float, core: int = 0) -> None:
        self.seconds, self.core = seconds, core
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> "CpuHog":
        core = self.core

        def pin() -> None:
            if hasattr(os, "sched_setaffinity"):
                os.sched_setaffinity(0, {core})

        self.proc = subprocess.Popen([sys.executable, "-c", SPIN.format(s=self.seconds)], preexec_fn=pin)
        return self

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()


# the fixed work's size wherever it serves as the host's speed reference (here and in
# `arborseg bench network`), so that the figures of both benches are of the same work
REFERENCE_PASSES = 20


def add_arguments(p) -> None:
    p.add_argument("--seconds", type=float, default=8.0, help="length of each of the two phases (default 8)")
    p.add_argument("--passes", type=int, default=REFERENCE_PASSES,
                   help=f"element-wise passes per call (default {REFERENCE_PASSES}, 2-4 ms)")


def fixed_work(passes: int):
    """The timed call: the same bytes and the same operations every time."""
    a = np.linspace(0.5, 20.0, 512 * 424, dtype=np.float32)
    b = np.empty_like(a)

    def call() -> np.ndarray:
        for _ in range(passes):
            np.multiply(a, np.float32(1.0001), out=b)
            np.sqrt(b, out=b)
        return b
    return call


def sample(call, seconds: float, gap_s: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """Wall and thread-CPU ms per call for ``seconds``; a short sleep between calls, as a stage
    that waits for its next frame has."""
    wall, cpu = [], []
    call()
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        t, c = time.perf_counter_ns(), time.thread_time_ns()
        call()
        cpu.append((time.thread_time_ns() - c) / 1e6)
        wall.append((time.perf_counter_ns() - t) / 1e6)
        time.sleep(gap_s)
    return np.asarray(wall), np.asarray(cpu)


def summary(wall: np.ndarray, cpu: np.ndarray) -> dict:
    med = float(np.median(wall))
    return {"n": int(wall.size), "wall_median_ms": med, "wall_p99_ms": float(np.percentile(wall, 99)),
            "wall_max_ms": float(wall.max()), "cpu_median_ms": float(np.median(cpu)),
            "cpu_p99_ms": float(np.percentile(cpu, 99)), "tail_ratio": float(np.percentile(wall, 99)) / med}


def measure(seconds: float, passes: int = REFERENCE_PASSES) -> dict:
    """The two phases: {"alone": summary, "others_busy": summary + spinners_running, "spinners": N}."""
    if seconds <= 0 or passes < 1:
        raise ValueError(f"--seconds must be > 0 and --passes >= 1, got {seconds} and {passes}")
    call = fixed_work(passes)
    alone = summary(*sample(call, seconds))
    others = max(1, (os.cpu_count() or 2) - 1)
    spinners = [subprocess.Popen([sys.executable, "-c", SPIN.format(s=seconds + 5.0)]) for _ in range(others)]
    try:
        time.sleep(0.3)  # the spinners are running before the first timed call
        busy = summary(*sample(call, seconds))
        busy["spinners_running"] = sum(p.poll() is None for p in spinners)  # all through the phase
    finally:
        for p in spinners:
            p.kill()
            p.wait()
    return {"alone": alone, "others_busy": busy, "spinners": others}


def run(args) -> dict:
    m = measure(args.seconds, args.passes)
    busy = m["others_busy"]
    return {"name": "host", "median_ms": busy["wall_median_ms"], "p99_ms": busy["wall_p99_ms"],
            "fps": 1000.0 / busy["wall_median_ms"], "cores": os.cpu_count(), **m,
            "note": "fixed work on one thread; cpu_* inflating with wall_* means the core ran slower (host), "
                    "not that the thread waited"}
