"""`arborseg get`: the info / stats queries and the listing of live cameras, against real edges.

Each edge is `arborseg run` in its own process (analytic scene -> zenoh sink, no hardware),
peer mode on a loopback port, multicast scouting off; `arborseg get` runs as its own process.
"""
from __future__ import annotations

import json
import socket
import subprocess
import time

import pytest

from conftest import PY, ROOT, arborseg
from edge.cli.get_cmd import format_list, format_stats
from zenoh_util import free_port

# binds no fixed port, and measures no time but in its `timed` tests: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


def _edge(tmp_path, robot: str, camera: str, port: int, queryable: bool = True) -> subprocess.Popen:
    cfg = tmp_path / f"{robot}-{camera}.toml"
    cfg.write_text(f"""
[graph]
source = "scene"
sinks = ["zenoh"]

[scene]
width = 64
height = 48
frames = 0
fps = 10
live = true

[zenoh]
robot = "{robot}"
camera = "{camera}"
listen = ["tcp/127.0.0.1:{port}"]
labels_from = "gt"
queryable = {str(queryable).lower()}
""")
    proc = subprocess.Popen([PY, "-m", "edge.cli.main", "run", "--config", str(cfg), "--duration", "60", "--quiet"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 30
    while time.monotonic() < end:  # the zenoh sink listens once the graph is open
        if proc.poll() is not None:
            raise AssertionError(f"edge exited: {proc.stderr.read()}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            time.sleep(0.5)  # a first frame, so info knows the intrinsics
            return proc
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise AssertionError("edge never listened")


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def front(tmp_path_factory):
    port = free_port()
    proc = _edge(tmp_path_factory.mktemp("front"), "orchard1", "front", port)
    yield f"tcp/127.0.0.1:{port}"
    _stop(proc)


@pytest.mark.slow
def test_info_reads_back_what_the_edge_publishes(front):
    p = arborseg("get", "--connect", front, "--robot", "orchard1", "--camera", "front", "--json", timeout=60)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert (doc["robot"], doc["camera"], doc["model"]) == ("orchard1", "front", "ground-truth")
    assert (doc["intrinsics"]["width"], doc["intrinsics"]["height"]) == (64, 48)
    assert doc["classes"]["names"] == ["ground", "sky", "trunk", "branch", "twig", "leaf"]
    assert doc["streams"]["labels"]["key"] == "arborseg/orchard1/front/labels"
    assert len(doc["edge"]) == 32  # the edge session's zenoh id, in hex

    p = arborseg("get", "--connect", front, "--robot", "orchard1", "--camera", "front", timeout=60)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0] == f"orchard1/front  (edge {doc['edge']})"
    assert "  model        ground-truth" in lines
    fx = doc["intrinsics"]["fx"]
    assert f"  intrinsics   64x48, fx {fx:.2f} fy {fx:.2f}, cx 31.50 cy 23.50 (pixel origin 0)" in lines
    assert any(x.split() == ["5", "leaf", "rgb(34,", "139,", "34)"] for x in lines), p.stdout
    assert any(x.startswith("  streams      labels ") and "arborseg/orchard1/front/labels" in x for x in lines)


@pytest.mark.timed
@pytest.mark.slow
def test_stats_gives_the_edge_rate(front):
    time.sleep(1.2)  # a full stats window since the edge started
    p = arborseg("get", "stats", "--connect", front, "--robot", "orchard1", "--camera", "front", "--json", timeout=60)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert 4 < doc["fps"] < 16 and doc["frames"] >= 10  # a 10 Hz scene
    assert doc["robot"] == "orchard1" and len(doc["edge"]) == 32
    text = format_stats(doc).splitlines()
    assert text[1] == (f"  rate         {doc['fps']:.1f} fps over {doc['window_s']:.1f} s, {doc['frames']} frames "
                       f"since start, last seq {doc['seq']}")


@pytest.mark.slow
def test_list_shows_live_cameras_and_forgets_a_stopped_one(front, tmp_path):
    port = free_port()
    down = _edge(tmp_path, "orchard2", "down", port, queryable=False)  # only its liveliness token tells
    try:
        both = ["--connect", front, "--connect", f"tcp/127.0.0.1:{port}"]
        p = arborseg("get", "--list", *both, "--json", timeout=60)
        assert p.returncode == 0, p.stderr
        cams = {(c["robot"], c["camera"]): c for c in json.loads(p.stdout)["cameras"]}
        assert set(cams) == {("orchard1", "front"), ("orchard2", "down")}
        assert cams["orchard1", "front"]["alive"] and cams["orchard1", "front"]["info"]["model"] == "ground-truth"
        assert cams["orchard2", "down"]["alive"] and cams["orchard2", "down"]["info"] is None
        rows = [x.split() for x in format_list(json.loads(p.stdout)["cameras"]).splitlines()]
        assert rows[0] == ["ROBOT", "CAMERA", "ALIVE", "MODEL", "SIZE", "CLASSES", "EDGE"]
        assert rows[1][:6] == ["orchard1", "front", "yes", "ground-truth", "64x48", "tree6/v1"]
        assert rows[2] == ["orchard2", "down", "yes", "-", "-", "-", "-"] and rows[3] == ["2", "cameras"]
    finally:
        _stop(down)
    p = arborseg("get", "--list", *both, "--json", timeout=60)  # the stopped edge's port is closed now
    assert p.returncode == 0, p.stderr
    assert [(c["robot"], c["camera"]) for c in json.loads(p.stdout)["cameras"]] == [("orchard1", "front")]


@pytest.mark.timed
@pytest.mark.slow
def test_nothing_answering_is_one_line_and_exit_1(front):
    p = arborseg("get", "--connect", front, "--robot", "nobody", "--timeout", "1", timeout=60)
    assert p.returncode == 1 and p.stdout == ""
    assert p.stderr.strip() == (f"arborseg: get: nothing answered within 1 s: no info from {front} "
                                "(robot nobody, camera cam0)")
    t0 = time.monotonic()
    p = arborseg("get", "--list", "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "1", timeout=60)
    assert p.returncode == 1 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "nothing answered within 1 s: no zenoh peer or router reachable at tcp/127.0.0.1:" in p.stderr
    assert time.monotonic() - t0 < 15



def test_a_bad_name_is_a_usage_error(capsys):
    from edge.cli.main import build_parser

    def main(argv):
        args = build_parser(only="get").parse_args(argv)
        return args.func(args)

    assert main(["get", "--robot", "a/b"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "arborseg: error: get --robot: expected letters, digits, '_', '-' or '.', got 'a/b'"
    assert main(["get", "--list", "--connect", "127.0.0.1:7447"]) == 2  # no PROTO/
    assert capsys.readouterr().err.startswith("arborseg: error: get --connect[0]: expected an endpoint")


def test_an_edge_id_is_always_32_hex_digits():
    """zenoh prints a 128-bit id without its leading zeros (about one id in 16 is 31 digits long):
    `get` gives every id at full width."""
    import zenoh

    from edge.cli.get_cmd import _zid

    class Replier:
        zid = "945c192e8c6920b6d2ee4e15df61a6"  # a real id as zenoh printed it, 30 digits

    assert _zid(Replier()) == "00945c192e8c6920b6d2ee4e15df61a6"
    assert _zid(None) == ""
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    for _ in range(40):
        with zenoh.open(conf) as s:
            z = _zid(s.info.zid())
            assert len(z) == 32 and int(z, 16) == int(str(s.info.zid()), 16)
