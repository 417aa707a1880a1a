"""Fault tolerance of a running graph (issue 10): a peer that goes away must not slow the
pipeline, and the link must come back by itself. Everything runs as real processes over
loopback: `arborseg run` as the edge, `arborseg subscribe` and `arborseg mavlink monitor`
as the peers."""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import time

import pytest

from conftest import PY, ROOT
from mavlink_helpers import Listener, of_type
from zenoh_util import free_port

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
    fps, seconds = 20, 17
    edge = edge_proc(tmp_path, f"""
[graph]
source = "scene"
sinks = ["zenoh"]
[scene]
width = 64
height = 48
frames = {fps * seconds}
fps = {fps}
live = true
[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
labels_from = "gt"
""")
    try:
        first = subscriber(port, "--duration", 60)
        time.sleep(3.0)
        first.send_signal(signal.SIGKILL)  # the ground station drops off the network
        first.communicate(timeout=10)
        time.sleep(10.0)
        second = subscriber(port, "--frames", 20, "--duration", 30)
        out2, err2 = second.communicate(timeout=40)
        out, err = edge.communicate(timeout=60)
    finally:
        if edge.poll() is None:
            edge.kill()
            edge.communicate()
    assert edge.returncode == 0, err
    summary = json.loads(out)
    assert summary["frames"] == fps * seconds and summary["drops"] == 0
    zen = summary["stages"]["zenoh"]
    # the sink kept consuming at the camera's rate through the outage (the 10 s gap is inside the run)
    assert zen["frames"] == fps * seconds and zen["fps"] >= 0.9 * fps
    assert summary["elapsed_s"] < seconds + 6
    assert second.returncode == 0, err2
    snap = json.loads(out2.strip().splitlines()[-1])
    labels = snap["streams"]["labels"]
    assert labels["received"] >= 20
    # what the returning peer got was published after the outage (frames of the run's last seconds)
    assert labels["last_seq"] >= fps * 13


@pytest.mark.slow
def test_mavlink_endpoint_gone_heartbeats_resume(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    fps, seconds = 20, 12
    edge = edge_proc(tmp_path, f"""
[graph]
source = "scene"
sinks = ["mavlink"]
[scene]
width = 64
height = 48
frames = {fps * seconds}
fps = {fps}
live = true
[mavlink]
url = "tcp:127.0.0.1:{port}"
reconnect_max_s = 0.5
""")
    try:
        first = Listener(f"tcpin:127.0.0.1:{port}", 3.0)
        events1, _ = first.result()  # the listener exits: the flight controller link is gone
        time.sleep(3.0)
        second = Listener(f"tcpin:127.0.0.1:{port}", 3.0)
        events2, _ = second.result()
        out, err = edge.communicate(timeout=60)
    finally:
        if edge.poll() is None:
            edge.kill()
            edge.communicate()
    assert edge.returncode == 0, err
    assert len(of_type(events1, "HEARTBEAT")) >= 2
    hb2 = of_type(events2, "HEARTBEAT")
    assert len(hb2) >= 2, "heartbeats resumed when the endpoint came back"
    assert all(e["src"] == [1, 196] for e in hb2)
    summary = json.loads(out)
    c = summary["stages"]["mavlink"]["counters"]
    assert c.get("reconnects", 0) >= 1 and c.get("link_lost", 0) >= 1
    assert summary["frames"] == fps * seconds and summary["drops"] == 0
