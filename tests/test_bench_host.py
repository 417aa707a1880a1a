"""`arborseg bench host`: the machine's own tail, through the real CLI."""
import json
import os
import subprocess

import numpy as np
import pytest

from conftest import arborseg
from edge.bench.host import fixed_work, summary

# its figures or timing windows hold only with nothing beside it: `make test` runs it alone
pytestmark = pytest.mark.alone


def test_fixed_work_is_the_same_every_call():
    # the timed call must be pure (same inputs, same bytes out) so that time differences are the host's
    call = fixed_work(3)
    first = call().copy()
    assert np.array_equal(call(), first)
    a = np.linspace(0.5, 20.0, 512 * 424, dtype=np.float32)
    assert np.array_equal(first, np.sqrt(a * np.float32(1.0001)))


def test_summary_math():
    s = summary(np.array([1.0, 2.0, 3.0, 100.0]), np.array([1.0, 1.0, 1.0, 1.0]))
    assert s["n"] == 4 and s["wall_median_ms"] == 2.5 and s["wall_max_ms"] == 100.0 and s["cpu_median_ms"] == 1.0
    assert 97.0 < s["wall_p99_ms"] < 100.0 and s["tail_ratio"] == s["wall_p99_ms"] / 2.5


def spinner_processes() -> list[str]:
    out = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True, check=True).stdout
    return [line for line in out.splitlines() if "np.sort(x)" in line]


@pytest.mark.slow
def test_bench_host_json_and_spinners_gone():
    p = arborseg("bench", "host", "--json", "--seconds", "0.6", timeout=60)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    cores = os.cpu_count()
    assert r["name"] == "host" and r["cores"] == cores and r["spinners"] == max(1, cores - 1)
    for phase in ("alone", "others_busy"):
        ph = r[phase]
        assert 0 < ph["wall_median_ms"] <= ph["wall_p99_ms"] <= ph["wall_max_ms"]
        # it sampled the whole phase: calls at its own pace (the median call + the 5 ms pause), a third
        # of that at least, however slow the host ran the work
        assert ph["n"] >= (600 / (ph["wall_median_ms"] + 5.0)) / 3, ph
        assert 0 < ph["cpu_median_ms"] <= ph["wall_median_ms"] * 1.05  # one thread: CPU never far above wall
    assert r["others_busy"]["spinners_running"] == r["spinners"]  # the load lasted the whole phase
    assert r["median_ms"] == r["others_busy"]["wall_median_ms"]
    assert spinner_processes() == []  # killed and reaped, not left burning the next test's cores
    bad = arborseg("bench", "host", "--seconds", "0", timeout=60)
    assert bad.returncode == 2 and "--seconds must be > 0" in bad.stderr
