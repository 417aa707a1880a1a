import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def arborseg(*args, timeout=120, check=False, env=None, **kw):
    """Run the real CLI in a subprocess (same interpreter as the tests)."""
    e = dict(os.environ)
    e.update(env or {})
    p = subprocess.run([PY, "-m", "edge.cli.main", *map(str, args)], cwd=kw.pop("cwd", ROOT), capture_output=True,
                       text=True, timeout=timeout, env=e, **kw)
    if check and p.returncode != 0:
        raise AssertionError(f"arborseg {' '.join(map(str, args))} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


class Lines:
    """A child process's text stream read line by line in the background, so that a test can wait
    for one line (a timeline anchored on what the child does, not on how long it took to start)
    while the pipe never fills, and still has every line afterwards."""

    def __init__(self, stream) -> None:
        self._queue: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, args=(stream,), daemon=True).start()

    def _pump(self, stream) -> None:
        for line in stream:
            self._queue.put(line)
        self._queue.put(None)

    def _next(self, end: float) -> str | None:
        """The next line; None once the stream has ended or the time ``end`` (monotonic) has passed."""
        try:
            line = self._queue.get(timeout=max(0.0, end - time.monotonic()))
        except queue.Empty:
            return None
        if line is None:
            self._queue.put(None)  # the end stays visible to the next call
            return None
        self.seen.append(line)
        return line

    def wait_for(self, matches, timeout: float = 30.0) -> str:
        """The first line (from here on) for which ``matches(line)`` holds."""
        end = time.monotonic() + timeout
        while (line := self._next(end)) is not None:
            if matches(line):
                return line
        raise AssertionError(f"no such line within {timeout:.0f} s; read so far:\n{''.join(self.seen)[-3000:]}")

    def text(self, timeout: float = 10.0) -> str:
        """Every line, once the stream has ended (the child exited)."""
        end = time.monotonic() + timeout
        while self._next(end) is not None:
            pass
        return "".join(self.seen)


def interrupt(proc: subprocess.Popen, out: Lines, err: Lines, timeout: float = 60.0) -> tuple[str, str]:
    """SIGINT a running `arborseg run` (as an operator stops it: drain, flush, exit 0); its stdout and stderr."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return out.text(), err.text()


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's loadgroup, each module is one group (its module fixtures are built once, on
    one worker) unless it names a group of its own: modules that share a fixed port share a group, so
    that they never run at the same time."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


@pytest.fixture
def small_intrinsics():
    from edge.frame import Intrinsics

    return Intrinsics(fx=100.0, fy=100.0, cx=31.5, cy=23.5, width=64, height=48)


def make_frame(intr, seq=0, seed=None, labels=True):
    from edge.frame import Frame

    rng = np.random.default_rng(seq if seed is None else seed)
    rgb = rng.integers(0, 256, (intr.height, intr.width, 3), dtype=np.uint8)
    mm = rng.integers(300, 9000, (intr.height, intr.width)).astype(np.uint16)
    mm[rng.random(mm.shape) < 0.05] = 0
    depth = mm.astype(np.float32) / np.float32(1000)
    depth[mm == 0] = np.nan
    lab = rng.integers(0, 6, (intr.height, intr.width), dtype=np.uint8) if labels else None
    return Frame.create(seq=seq, source_id="test", intrinsics=intr, rgb=rgb, depth=depth, gt_labels=lab,
                        t_capture_ns=1000 + seq, t_wall_ns=2000 + seq, gravity=(0, 1, 0), camera_height=1.5)


@pytest.fixture
def frame_factory(small_intrinsics):
    return lambda seq=0, **kw: make_frame(small_intrinsics, seq, **kw)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """A toy training set (training.toydata): 2 species x 2 instances x 3 frames, so the default
    split trains on 6 frames and tests on 6; one per test module, read-only."""
    from training.toydata import make_toy_dataset

    return make_toy_dataset(tmp_path_factory.mktemp("toy") / "data", species=2, instances=2, frames=3)


def toy_run_dict(root, out, name: str, defaults: dict, **sections) -> dict:
    """A training config (a dict for training.config.from_dict) for a tiny sync run of rgb_hha on
    ``root`` at 45x37 in batches of 2, written to OUT/NAME; ``defaults`` (a test module's own)
    and then ``sections`` update its sections key by key."""
    d = {"run": {"name": name, "out": str(out), "threads": 1},
         "data": {"root": str(root), "width": 45, "height": 37},
         "model": {"arch": "rgb_hha", "width_mult": 0.125, "pretrained": False},
         "schedule": {"mode": "sync", "batch_size": 2}}
    for part in (defaults, sections):
        for k, v in part.items():
            d.setdefault(k, {}).update(v)
    return d
