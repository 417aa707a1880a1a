"""`arborseg bench network`: the network alone on one core, bundles interleaved, the first the baseline."""
from __future__ import annotations

import json
import shutil

import pytest

from conftest import arborseg

# its figures or timing windows hold only with nothing beside it: `make test` runs it alone
pytestmark = pytest.mark.alone


def test_times_each_bundle_on_its_probe_and_reports_ratios_to_the_first(tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree("models/default", copy)
    p = arborseg("bench", "network", "models/default", copy, "--repeat", "4", "--json", timeout=120, check=True)
    r = json.loads(p.stdout)
    assert r["threads"] == 1 and r["n"] == 4
    first, second = r["bundles"]
    assert first["bundle"] == "models/default" and second["bundle"] == str(copy)
    assert first["input"] == "256x212" and first["cpu_ratio"] == 1.0
    assert r["cpu_median_ms"] == first["cpu_median_ms"] > 0 and r["median_ms"] == first["wall_median_ms"]
    assert second["cpu_ratio"] == second["cpu_median_ms"] / first["cpu_median_ms"]
    # one thread: the process's CPU over a call is about its wall time, never twice it
    assert first["cpu_median_ms"] < 1.5 * first["wall_median_ms"]
    # the host's fixed work timed in the same rounds: each bundle's time in units of it
    ref = r["host_reference"]["cpu_median_ms"]
    assert ref > 0 and "20 passes" in r["host_reference"]["work"]
    for b in (first, second):
        assert b["per_host_reference"] == b["cpu_median_ms"] / ref
    # the network (a few ms or more) and 20 element-wise passes over 217k floats are of the
    # same order on any CPU: a reference that was not run, or ran nothing, would be far off
    assert 0.3 < first["per_host_reference"] < 100


def test_a_bundle_without_probe_is_one_line_and_exit_2(tmp_path):
    copy = tmp_path / "noprobe"
    shutil.copytree("models/default", copy)
    (copy / "probe.npz").unlink()
    p = arborseg("bench", "network", copy, "--repeat", "3", timeout=60)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().count("\n") == 0 and "no self-test probe" in p.stderr and str(copy) in p.stderr
    p = arborseg("bench", "network", tmp_path / "missing", "--repeat", "3", timeout=60)
    assert p.returncode == 2 and p.stderr.strip().count("\n") == 0 and "missing" in p.stderr
