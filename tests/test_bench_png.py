"""`arborseg bench png`: the shipped PNG settings against libpng's defaults on the bundled recording."""
from __future__ import annotations

import json
import subprocess
import sys

import zlib

import numpy as np
import pytest

from edge.bench import png
from edge.recording.codec import decode_png, encode_png

# its figures or timing windows hold only with nothing beside it: `make test` runs it alone
pytestmark = pytest.mark.alone


def _args(**kw):
    import argparse

    a = dict(data="data/demo", frames=3, repeat=1, level=1, json=True)
    a.update(kw)
    return argparse.Namespace(**a)


def test_reports_each_kind_with_sizes_and_ratios():
    r = png.run(_args())
    assert set(r["kinds"]) == {"rgb", "depth", "labels"}
    for kind, k in r["kinds"].items():
        assert k["frames"] == 3
        assert k["bytes_mean"]["shipped"] > 0 and k["bytes_mean"]["libpng_defaults"] > 0
        assert k["size_ratio"] == k["bytes_mean"]["shipped"] / k["bytes_mean"]["libpng_defaults"]
    # the "up" filter with libdeflate: label maps below libpng's default output, at a third of its time
    assert r["kinds"]["labels"]["size_ratio"] < 0.95
    for kind, k in r["kinds"].items():
        assert k["time_ratio_one_filter_rle"] == (k["cpu_median_ms"]["shipped"]
                                                  / k["cpu_median_ms"]["libpng_one_filter_rle"])
    assert r["median_ms"] == sum(k["cpu_median_ms"]["shipped"] for k in r["kinds"].values())


def test_shipped_colour_png_is_lossless_and_uses_one_filter():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (21, 34, 3), dtype=np.uint8)
    data = encode_png(img)
    assert np.array_equal(decode_png(data, "x", kind="rgb"), img)
    # every row of the image data is filtered with Sub (filter type byte 1)
    idat = b"".join(data[i + 8:i + 8 + int.from_bytes(data[i:i + 4], "big")]
                    for i in _chunks(data, b"IDAT"))
    rows = zlib.decompress(idat)
    stride = 1 + 34 * 3
    assert {rows[r * stride] for r in range(21)} == {1}


def _chunks(data: bytes, kind: bytes):
    i = 8
    while i < len(data):
        n = int.from_bytes(data[i:i + 4], "big")
        if data[i + 4:i + 8] == kind:
            yield i
        i += 12 + n


def test_bad_frame_count_is_one_line_exit_2():
    p = subprocess.run([sys.executable, "-m", "edge.cli.main", "bench", "png", "--frames", "0", "--json"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == ["arborseg: error: --frames: expected >= 1, got 0"]
    assert json.loads(p.stdout or "null") is None
