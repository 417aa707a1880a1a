"""`arborseg bench zenoh --json` runs end to end (small frames, few of them) and reports its figures."""
from __future__ import annotations

import json

import pytest

from conftest import arborseg

# its figures or timing windows hold only with nothing beside it: `make test` runs it alone
pytestmark = pytest.mark.alone


@pytest.mark.slow
def test_bench_zenoh_json_reports_latency_of_received_frames():
    p = arborseg("bench", "zenoh", "--json", "--size", "64x48", "--frames", "30", "--fps", "60", "--unique", "2",
                 timeout=120, check=True)
    r = json.loads(p.stdout)
    assert r["name"] == "zenoh" and r["size"] == "64x48"
    assert r["received_png"] == 30 and r["received_raw"] == 30, "loopback with a listening receiver loses nothing"
    assert r["n"] == 20  # 30 minus 10 warm-up
    assert 0 < r["median_ms"] <= r["p99_ms"]
    assert r["raw_median_ms"] > 0 and r["png_over_raw_ratio"] > 0
    assert 0 < r["png_bytes_median"] < r["raw_bytes"] == 64 * 48
    assert r["errors"] == [] and r["shared_memory"] is False
    assert r["fps"] > 0


def test_bench_zenoh_rejects_too_few_frames():
    p = arborseg("bench", "zenoh", "--frames", "5", timeout=60)
    assert p.returncode == 2 and "--frames: at least 20" in p.stderr
