"""`arborseg probe` on a machine with no cameras (and, here, no libfreenect2)."""
import json
import sys

import pytest

from conftest import arborseg

# binds no fixed port, and measures no time but in its benchmark (`alone`): `make test` runs it beside another
# module (pytest-xdist)
pytestmark = pytest.mark.parallel

ENV = {"DEPTHAI_LEVEL": "error"}


@pytest.mark.slow
def test_probe_says_no_devices_and_lists_versions():
    from importlib.metadata import version

    p = arborseg("probe", timeout=20, env=ENV)
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert "summary: no cameras connected" in out
    assert f"depthai                        {version('depthai')}" in out
    assert "OAK devices (depthai):\n  none found" in out
    # what is missing comes with how to get it
    assert "pylibfreenect2                 MISSING" in out and "deploy/build-libfreenect2.sh" in out


@pytest.mark.slow
def test_probe_json_and_require():
    p = arborseg("probe", "--json", timeout=20, env=ENV)
    assert p.returncode == 0
    r = json.loads(p.stdout)
    assert r["oakd"] == {"available": True, "devices": []}
    libs = {lib["name"]: lib for lib in r["libraries"]}
    assert libs["numpy"]["version"] and libs["pylibfreenect2"]["version"] is None and "install" in libs["pylibfreenect2"]
    assert arborseg("probe", "--require", "oakd", timeout=20, env=ENV).returncode == 1


def test_probe_lists_kinects_through_the_library(monkeypatch):
    # the fake pylibfreenect2 module of test_kinect2 stands in for the hardware boundary
    from test_kinect2 import fake_freenect2

    from edge.cameras.probe import format_report, kinect_devices

    monkeypatch.setitem(sys.modules, "pylibfreenect2", fake_freenect2(serials=("A1", "B2")))
    r = kinect_devices()
    assert r == {"available": True, "devices": [{"serial": "A1"}, {"serial": "B2"}]}
    text = format_report({"libraries": [], "oakd": {"available": True, "devices": []}, "kinect2": r})
    assert "serial=A1" in text and "summary: 2 camera(s) connected" in text


def test_probe_help_and_import_stay_light():
    p = arborseg("probe", "--help", timeout=20)
    assert p.returncode == 0 and "--require" in p.stdout
    code = ("import sys, edge.cli.main as m; m.build_parser('probe'); import edge.stages.oakd, edge.stages.kinect2; "
            "import edge.cameras.probe; bad=[x for x in ('depthai','torch','pylibfreenect2') if x in sys.modules]; "
            "print(bad)")
    import subprocess

    from conftest import PY, ROOT

    out = subprocess.run([PY, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.stdout.strip() == "[]", out.stderr


@pytest.mark.slow
def test_camera_configs_validate_without_devices_and_name_the_key():
    p = arborseg("validate", "--set", "graph.source=oakd", "--set", "oakd.fps=0", timeout=20)
    assert p.returncode == 2 and "oakd.fps: expected 0 < fps <= 120, got 0.0" in p.stderr
    p = arborseg("validate", "--set", "graph.source=kinect2", "--set", "kinect2.pipeline=gpu", timeout=20)
    assert p.returncode == 2 and "kinect2.pipeline: expected cpu, opengl, opencl or cuda" in p.stderr
    p = arborseg("validate", "--set", "graph.source=oakd", "--set", "oakd.replay=/x", "--set", "oakd.record_mcap=/y", timeout=20)
    assert p.returncode == 2 and "oakd.record_mcap" in p.stderr
    assert arborseg("validate", "--set", "graph.source=oakd", timeout=20).returncode == 0


@pytest.mark.alone
@pytest.mark.slow
def test_bench_cameras_json():
    import importlib.util

    p = arborseg("bench", "cameras", "--json", "--repeat", "5", "--probes", "1", "--size", "64x48", timeout=60, env=ENV)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["name"] == "cameras" and r["n"] == 5 and r["size"] == "64x48"
    assert r["median_ms"] > 0 and r["p99_ms"] >= r["median_ms"] and r["kinect2_convert_median_ms"] > 0
    if importlib.util.find_spec("depthai"):
        assert r["oakd_convert_ratio_vs_baseline"] > 0 and r["oakd_probe_median_ms"] > 0
