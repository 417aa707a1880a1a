"""Helpers for the MAVLink tests: free loopback ports, a known frame, a listener process.

The listener is the real `arborseg mavlink monitor --json` in its own process (a
pymavlink endpoint), so every test that receives also exercises the monitor.
"""
from __future__ import annotations

import json
import math
import os
import selectors
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# The known frame: 64x48, fx = fy = 100, cx = 31.5, cy = 23.5; 8 sectors, band rows 12..35.
W, H = 64, 48
BAND_ROWS = range(12, 36)
GROUND, SKY, TRUNK, BRANCH, TWIG, LEAF = range(6)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def known_intrinsics():
    from edge.frame import Intrinsics

    return Intrinsics(fx=100.0, fy=100.0, cx=31.5, cy=23.5, width=W, height=H)


def known_arrays():
    """depth (m) and 6-class labels; per sector (8 columns each, see test_mavlink_pure):
    0 trunk 2.50 m | 1 branch 1.80 m + 3 flying pixels at 0.50 m | 2 leaf 1.20 m |
    3 three twig pixels at 1.00 m | 4 trunk 0.10 m (closer than min) | 5 no valid depth |
    6 trunk 12 m in the band, 1.00 m outside it | 7 trunk 3.00 + 0.01 k m, k = 0..191.
    Everything else: ground at 8 m."""
    depth = np.full((H, W), 8.0, np.float32)
    lab = np.full((H, W), GROUND, np.uint8)
    b = slice(12, 36)
    lab[b, 0:8], depth[b, 0:8] = TRUNK, 2.5
    lab[b, 8:16], depth[b, 8:16] = BRANCH, 1.8
    depth[20, 9], depth[25, 12], depth[30, 15] = 0.5, 0.5, 0.5
    lab[b, 16:24], depth[b, 16:24] = LEAF, 1.2
    lab[20, 24:27], depth[20, 24:27] = TWIG, 1.0
    lab[b, 32:40], depth[b, 32:40] = TRUNK, 0.1
    depth[:, 40:48] = np.nan
    lab[:, 48:56], depth[:, 48:56] = TRUNK, 1.0
    depth[b, 48:56] = 12.0
    lab[b, 56:64] = TRUNK
    ramp = 3.0 + 0.01 * np.arange(24 * 8, dtype=np.float64)
    np.random.default_rng(7).shuffle(ramp)
    depth[b, 56:64] = ramp.reshape(24, 8).astype(np.float32)
    return depth, lab


class KnownFrameSource:
    """The known frame again and again, with fresh capture times, paced like a camera."""

    ROLE = "source"
    live = True

    def __init__(self, frames: int, fps: float = 30.0, age_s: float = 0.0) -> None:
        self.frames, self.fps, self.age_s = frames, fps, age_s

    def open(self, ctx) -> None:
        self.depth, self.labels = known_arrays()
        self.intr = known_intrinsics()
        self.k = 0
        self.t0 = time.monotonic()

    def read(self):
        from edge.frame import Frame

        if self.k >= self.frames:
            return None
        delay = self.t0 + self.k / self.fps - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        rgb = np.zeros((H, W, 3), np.uint8)
        t = time.monotonic_ns() - int(self.age_s * 1e9)
        f = Frame.create(seq=self.k, source_id="known", intrinsics=self.intr, rgb=rgb, depth=self.depth,
                         gt_labels=self.labels, t_capture_ns=t)
        self.k += 1
        return f

    def close(self) -> None:
        pass


def sink_config(**overrides):
    from edge.stages.mavlink_sink import MavlinkConfig

    cfg = MavlinkConfig(sectors=8, band=[0.25, 0.75], min_distance_m=0.3, max_distance_m=10.0, clear_value="max_plus_one")
    for k, v in overrides.items():
        setattr(cfg, k, v)
    cfg.validate()
    return cfg


def run_sink(cfg, source):
    """Run source -> mavlink sink through the threaded runner; returns (sink, summary)."""
    from edge.runner import Graph, GraphOptions, GraphRunner
    from edge.stages.mavlink_sink import MavlinkSink

    sink = MavlinkSink(cfg)
    g = Graph(source=("known", source), sinks=[("mavlink", sink)])
    summary = GraphRunner(g, GraphOptions(mode="threaded")).run()
    return sink, summary


class Listener:
    """`arborseg mavlink monitor URL --json --duration S` in its own process."""

    def __init__(self, url: str, duration: float, *extra: str) -> None:
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "edge.cli.main", "mavlink", "monitor", url, "--json", "--duration", str(duration),
             *extra], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self.duration = duration
        self._wait_ready()

    def _wait_ready(self, timeout: float = 20.0) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stderr, selectors.EVENT_READ)
        end = time.monotonic() + timeout
        seen = ""
        while time.monotonic() < end:
            if sel.select(timeout=0.2):
                line = self.proc.stderr.readline()
                seen += line
                if line.startswith("listening on"):
                    return
                if not line and self.proc.poll() is not None:
                    break
        self.proc.kill()
        raise AssertionError(f"listener did not start: {seen}")

    def result(self) -> tuple[list[dict], dict]:
        out, err = self.proc.communicate(timeout=self.duration + 20)
        lines = [json.loads(x) for x in out.splitlines() if x.strip()]
        assert lines and lines[-1]["type"] == "SUMMARY", f"no summary from the listener:\n{out[-2000:]}\n{err[-2000:]}"
        return lines[:-1], lines[-1]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate(timeout=10)


def of_type(events, kind):
    return [e for e in events if e["type"] == kind]


def deg(x: float) -> float:
    return math.degrees(x)
