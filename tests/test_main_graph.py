"""The shipped graph (edge/default.toml, as `make demo` runs it) on this machine: live semantics,
per-sink queues, fresh MAVLink hints, also beside a CPU hog. Real zenoh, real MAVLink over UDP to an
independent listener process, real files."""
import socket

import pytest

from conftest import arborseg

# its figures or timing windows hold only with nothing beside it: `make test` runs it alone
pytestmark = pytest.mark.alone


def _free_port(kind=socket.SOCK_STREAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_the_stats_say_how_many_frames_were_dropped_and_where(tmp_path):
    # the replay at 8x its recorded 30 Hz offers 240 frames/s, more than the chain takes on any machine
    p = arborseg("run", "--duration", "5", "--set", "synthetic.loop=true", "--set", "synthetic.speed=8",
                 "--set", f'zenoh.listen=["tcp/127.0.0.1:{_free_port()}"]',
                 "--set", f'mavlink.url="udpout:127.0.0.1:{_free_port(socket.SOCK_DGRAM)}"',
                 "--set", f'recorder.out="{tmp_path / "rec"}"', "--set", f'overlay.out="{tmp_path / "ov"}"',
                 timeout=120)
    assert p.returncode == 0, p.stderr
    total = next(l for l in p.stdout.splitlines() if l.startswith("total:"))
    # what the chain could not take was replaced by a newer frame, and the stats line says where
    assert "(newest frame won at synthetic->cleanup" in total, total
    edges = {l.split(":")[0]: l for l in p.stdout.splitlines() if l.startswith("edge ")}
    assert "policy=latest capacity=1" in edges["edge synthetic->cleanup"]
    assert "policy=block capacity=120 drops=0" in edges["edge infer->recorder"]
    assert "policy=latest capacity=1" in edges["edge infer->zenoh"]
    lines = (tmp_path / "rec" / "frames.jsonl").read_text().splitlines()
    chain = int(total.split()[1])
    assert len(lines) == chain  # the recorder lost nothing the chain finished


@pytest.mark.slow
def test_the_main_graph_beside_a_cpu_hog_drops_only_at_the_entry_and_keeps_hints_fresh():
    """A hog pinned to core 0 for the whole run: what the slowed chain cannot take is dropped at its
    entry instead of queueing, and every hint the autopilot receives is fresh. How many frames that is
    depends on the host (none on a fast one: the chain then keeps up beside the hog); that each frame
    offered is either finished or counted at the entry does not. The entry drops themselves are made
    certain by test_the_stats_say_how_many_frames_were_dropped_and_where."""
    from edge.bench.pipeline import main_graph

    m = main_graph(12.0, hog_core=0)
    assert m["hog_ran_throughout"]
    entry = m["drops_by_edge"].get("synthetic->cleanup", 0)
    assert m["source_frames"] == m["chain_frames"] + entry, m
    assert m["source_frames"] >= 0.8 * 30 * 12, m  # the paced source kept (near) its 30 Hz beside the hog
    # past the chain only the newest-frame sinks may drop (a slow overlay writer, say), never the recorder
    assert set(m["drops_by_edge"]) - {"synthetic->cleanup"} <= {"infer->zenoh", "infer->mavlink", "infer->overlay"}
    assert m["obstacle_distance_rx_hz"] >= 5.0, m
    assert m["hint_age_max_ms"] <= 500 and m["rule_violations"] == 0
    # a queueing graph's latency grows with the run (seconds within a minute); this one's stays bounded
    assert m["capture_to_publish_p99_ms"] < 500
    assert m["recorded_on_disk"] == m["recorder_frames"] == m["chain_frames"]
    # the shipped model scores 0.847 on data/demo through this graph; dropping frames must not cost accuracy
    assert m["tree_accuracy"] > 0.83


def test_the_first_frame_through_the_shipped_graph_imports_nothing(tmp_path):
    """Every stage pays its imports and first calls in open(): an import on the first frame (numba's
    half second, numpy's generators) lands on a live stream's first hints, which the autopilot
    would get hundreds of milliseconds old."""
    import subprocess
    import sys

    from conftest import ROOT

    code = f"""
import sys
from edge.config import load_config, instantiate
from edge.stage import StageContext
cfg = load_config(None, ['zenoh.listen=["tcp/127.0.0.1:{_free_port()}"]',
                         'mavlink.url="udpout:127.0.0.1:{_free_port(socket.SOCK_DGRAM)}"',
                         'recorder.out="{tmp_path / "rec"}"', 'overlay.out="{tmp_path / "ov"}"'])
g = instantiate(cfg)
every = [g.source] + list(g.stages) + list(g.sinks)
for name, obj in reversed(every):
    obj.open(StageContext(name=name))
before = set(sys.modules)
frame = g.source[1].read()
for name, stage in g.stages:
    frame = stage.process(frame)
for name, sink in g.sinks:
    sink.consume(frame)
for name, obj in every:
    obj.close()
print(frame.labels is not None, sorted(set(sys.modules) - before))
"""
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split() == ["True", "[]"], p.stdout
