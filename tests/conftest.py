import os
import subprocess
import sys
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
