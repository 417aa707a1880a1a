"""Benchmarks behind `arborseg bench NAME`. Each module has add_arguments(p) and run(args) -> dict.

Every result carries at least name, median_ms, p99_ms and fps. Figures are medians over
repeated runs; where a baseline makes sense it is measured in the same process and the
ratio reported, because these machines are noisy.
"""
from __future__ import annotations

import time

import numpy as np

from ..sizes import parse_size  # noqa: F401 - the benches take --size through here

BENCHES: dict[str, tuple[str, str]] = {
    "pipeline": ("edge.bench.pipeline", "frames through the runner: replay -> recorder, and the runner's own overhead"),
    "hha": ("edge.bench.hha", "HHA encoding (gupta with gravity estimation, normalized with gravity given) vs a straightforward baseline"),
    "cleanup": ("edge.bench.cleanup", "depth cleanup (range, flying pixels, median, hole fill) vs a straightforward baseline"),
    "zenoh": ("edge.bench.zenoh", "labels published at 30 Hz over zenoh, received in another process: latency"),
    "cameras": ("edge.bench.cameras", "camera sources' host-side conversion (oakd, kinect2) and the fast OAK probe"),
    "mavlink": ("edge.bench.mavlink", "hint rates and hint age at send: scene at 30 fps -> mavlink sink -> monitor"),
    "png": ("edge.bench.png", "PNG encoding of a recording's colour, depth and labels: shipped settings vs libpng's defaults"),
    "network": ("edge.bench.network", "the network alone on its self-test frame, one core by default: bundles interleaved"),
    "host": ("edge.bench.host", "this machine's own tail: fixed work on one thread, alone and with the other cores busy"),
}


def timings_ms(fn, repeat: int, warmup: int = 2) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(repeat)
    for i in range(repeat):
        t = time.perf_counter_ns()
        fn()
        out[i] = (time.perf_counter_ns() - t) / 1e6
    return out


def wall_and_cpu_ms(fn, repeat: int, warmup: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Wall-clock and this thread's CPU time per call (ms). On a loaded machine the CPU time
    is the steadier figure for single-threaded work; report it next to the wall median."""
    for _ in range(warmup):
        fn()
    wall = np.empty(repeat)
    cpu = np.empty(repeat)
    for i in range(repeat):
        t, c = time.perf_counter_ns(), time.thread_time_ns()
        fn()
        cpu[i] = (time.thread_time_ns() - c) / 1e6
        wall[i] = (time.perf_counter_ns() - t) / 1e6
    return wall, cpu


def stats(name: str, samples_ms, **extra) -> dict:
    a = np.asarray(samples_ms, dtype=np.float64)
    med = float(np.median(a))
    return {"name": name, "median_ms": med, "p99_ms": float(np.percentile(a, 99)),
            "fps": 1000.0 / med if med > 0 else None, "n": int(a.size), **extra}


def free_port(kind: int | None = None) -> int:
    """A free loopback port (TCP, or the given socket kind) for a helper process of a bench."""
    import socket

    with socket.socket(socket.AF_INET, kind or socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def end_process(proc, timeout: float = 10.0, terminate: bool = True):
    """Stop a helper process (SIGTERM first unless ``terminate`` is False) and collect its output;
    one that does not end within ``timeout`` is killed. Returns (stdout, stderr)."""
    import subprocess

    if terminate and proc.poll() is None:
        proc.terminate()
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()
