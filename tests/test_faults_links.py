"""Fault tolerance of a running graph: a peer that goes away must not slow the pipeline, and
the link must come back by itself. Everything runs as real processes over loopback: `arborseg
run` as the edge, `arborseg subscribe` and `arborseg mavlink monitor` as the peers. Each
timeline starts once the edge is seen working, and the edge runs until the test stops it, so a
host that starts processes slowly does not shorten what each peer gets to see."""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import time

import pytest

from conftest import PY, ROOT, Lines, interrupt
from mavlink_helpers import Listener, of_type
from zenoh_util import first_seq, free_port, receiving_labels

pytestmark = pytest.mark.slow


def edge_proc(tmp_path, text: str) -> subprocess.Popen:
    cfg = tmp_path / "edge.toml"
    cfg.write_text(text)
    return subprocess.Popen([PY, "-m", "edge.cli.main", "run", "--config", str(cfg), "--json"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def subscriber(port: int, *args) -> subprocess.Popen:
    return subprocess.Popen([PY, "-m", "edge.cli.main", "subscribe", "--connect", f"tcp/127.0.0.1:{port}", "--json",
                             "--interval", "0.5", *map(str, args)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_zenoh_peer_gone_for_10_s_pipeline_keeps_rate_and_publishing_resumes(tmp_path):
    port = free_port()
    fps = 20
    edge = edge_proc(tmp_path, f"""
[graph]
source = "scene"
sinks = ["zenoh"]
[scene]
width = 64
height = 48
frames = 0
fps = {fps}
live = true
[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
labels_from = "gt"
""")
    edge_out, edge_err = Lines(edge.stdout), Lines(edge.stderr)
    try:
        first = subscriber(port, "--duration", 60)
        Lines(first.stderr).wait_for(receiving_labels)
        flowing = time.monotonic()  # frames reach the ground station
        time.sleep(1.0)
        first.send_signal(signal.SIGKILL)  # the ground station drops off the network
        first.wait(timeout=10)
        time.sleep(10.0)
        back = time.monotonic()
        second = subscriber(port, "--frames", 20, "--duration", 30)
        out2, err2 = second.communicate(timeout=40)
    finally:
        out, err = interrupt(edge, edge_out, edge_err)
    assert edge.returncode == 0, err
    summary = json.loads(out)
    src, zen = summary["stages"]["scene"], summary["stages"]["zenoh"]
    # the sink kept up with the camera through the outage: a publisher held by the lost peer would drop
    # most of the 10 s; a loaded host may cost a frame or two, a drop being the newest frame winning
    assert zen["frames"] + summary["drops"] == src["frames"] and summary["drops"] <= 0.02 * src["frames"], summary
    assert zen["fps"] >= 0.9 * src["fps"]
    # and the graph spent its time streaming: opening the sink and the final drain are a small part of it
    assert summary["elapsed_s"] < 1.3 * (src["frames"] - 1) / src["fps"]
    assert second.returncode == 0, err2
    snap = json.loads(out2.strip().splitlines()[-1])
    labels = snap["streams"]["labels"]
    assert labels["received"] >= 20
    # what the returning peer got was published after the outage: the camera was at least this far
    # along when it came back (it ran since frames were seen flowing, at the pace measured above)
    assert first_seq(labels) >= 0.8 * src["fps"] * (back - flowing), (labels, src["fps"], back - flowing)


@pytest.mark.slow
def test_mavlink_endpoint_gone_heartbeats_resume(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    fps = 20
    edge = edge_proc(tmp_path, f"""
[graph]
source = "scene"
sinks = ["mavlink"]
[scene]
width = 64
height = 48
frames = 0
fps = {fps}
live = true
[mavlink]
url = "tcp:127.0.0.1:{port}"
reconnect_max_s = 0.5
""")
    edge_out, edge_err = Lines(edge.stdout), Lines(edge.stderr)
    try:
        # the sink is open and retries the link nobody listens on yet: the edge is up
        edge_err.wait_for(lambda line: "not reachable yet" in line)
        first = Listener(f"tcpin:127.0.0.1:{port}", 3.0)
        events1, _ = first.result()  # the listener exits: the flight controller link is gone
        time.sleep(3.0)
        second = Listener(f"tcpin:127.0.0.1:{port}", 3.0)
        events2, _ = second.result()
    finally:
        out, err = interrupt(edge, edge_out, edge_err)
    assert edge.returncode == 0, err
    assert len(of_type(events1, "HEARTBEAT")) >= 2
    hb2 = of_type(events2, "HEARTBEAT")
    assert len(hb2) >= 2, "heartbeats resumed when the endpoint came back"
    assert all(e["src"] == [1, 196] for e in hb2)
    summary = json.loads(out)
    c = summary["stages"]["mavlink"]["counters"]
    assert c.get("reconnects", 0) >= 1 and c.get("link_lost", 0) >= 1
    sink = summary["stages"]["mavlink"]
    assert sink["frames"] + summary["drops"] == summary["frames"] > 0 and summary["drops"] <= 0.02 * summary["frames"]
