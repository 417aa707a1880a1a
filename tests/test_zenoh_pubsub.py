"""Publisher and subscriber in separate processes over loopback, shared memory off.

The publisher is the real sink (in tests/zenoh_publish_helper.py or `arborseg run`), the
subscriber the real `arborseg subscribe` or a plain zenoh client; every zenoh session is
tcp/127.0.0.1 with multicast scouting off and shared memory off.
"""
from __future__ import annotations

import json
import signal
import subprocess
import time

import numpy as np
import pytest

from conftest import PY, ROOT, Lines, arborseg, interrupt
from zenoh_util import (PLAIN, first_seq, free_port, read_json_line, receiving_labels, scene_frames, sha,
                        start_publisher, stop)



def subscribe_proc(*args) -> subprocess.Popen:
    return subprocess.Popen([PY, "-m", "edge.cli.main", "subscribe", "--json", "--interval", "0.5", *map(str, args)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 30.0) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"subscribe failed ({proc.returncode}):\n{err}"
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.slow
def test_label_png_round_trip_is_bit_exact_and_subscriber_may_start_first(tmp_path):
    from edge.zenoh.render import masked_depth_mm
    from edge.zenoh.schema import decode_depth_mm, decode_labels

    port = free_port()
    n = 12
    # The subscriber starts first: the publisher is not even listening yet.
    sub = subscribe_proc("--connect", f"tcp/127.0.0.1:{port}", "--save", tmp_path, "--frames", n, "--duration", 25)
    pub = start_publisher(f"tcp/127.0.0.1:{port}", n, wait_subscriber=10)
    try:
        read_json_line(pub)
        done = read_json_line(pub)
        assert done == {"published": n, "matched": True}
        snap = finish(sub)
    finally:
        stop(pub)
    # Frames go out with congestion control 'drop' (publishing must never block the pipeline), so on a
    # loaded machine one sample may be dropped; every sample that arrives must be bit-exact.
    assert snap["streams"]["labels"]["received"] >= n - 1
    expected = scene_frames(n)
    saved = {int(p.stem) for p in (tmp_path / "labels").glob("*.png")}
    assert len(saved) == snap["streams"]["labels"]["received"] and saved <= set(range(n))
    for f in expected:
        if f.seq not in saved:
            continue
        data = (tmp_path / "labels" / f"{f.seq:06d}.png").read_bytes()
        got = decode_labels(data, "saved labels", (48, 64))
        assert got.dtype == np.uint8 and np.array_equal(got, f.gt_labels), f"labels of seq {f.seq} differ"
        depth = decode_depth_mm((tmp_path / "masked_depth" / f"{f.seq:06d}.png").read_bytes(), "saved depth")
        assert np.array_equal(depth, masked_depth_mm(f.depth, f.gt_labels))
        assert not depth[f.gt_labels == 5].any(), "leaf pixels must be removed from masked_depth"
    # overlays are saved as PNG, one per received overlay, the size of the frame
    import cv2

    overlays = sorted((tmp_path / "overlay").glob("*.png"))
    assert overlays and cv2.imread(str(overlays[-1])).shape == (48, 64, 3)
    # the station computed class fractions of the last labels it decoded
    last = expected[-1].gt_labels
    assert snap["class_fractions"]["leaf"] == pytest.approx(float((last == 5).mean()))
    assert snap["edge_stats"]["model"] == "ground-truth"


@pytest.mark.slow
def test_late_joiner_gets_the_latest_sample_and_info():
    port = free_port()
    n = 7
    pub = start_publisher(f"tcp/127.0.0.1:{port}", n, hold=30)
    try:
        read_json_line(pub)
        assert read_json_line(pub) == {"published": n, "matched": False}
        # Nobody subscribed while the frames went out; a station joining now still sees the last one.
        sub = subscribe_proc("--connect", f"tcp/127.0.0.1:{port}", "--duration", 2.5)
        snap = finish(sub)
    finally:
        stop(pub)
    labels = snap["streams"]["labels"]
    assert labels["received"] == 1 and labels["last_seq"] == n - 1
    assert snap["streams"]["masked_depth"]["last_seq"] == n - 1
    assert snap["streams"]["overlay"]["last_seq"] == n - 1
    last = scene_frames(n)[-1]
    assert snap["class_fractions"]["sky"] == pytest.approx(float((last.gt_labels == 1).mean()))
    info = snap["info"]
    assert info["schema"] == 1
    assert info["intrinsics"]["width"] == 64 and info["intrinsics"]["height"] == 48
    assert info["intrinsics"]["fx"] == pytest.approx(last.intrinsics.fx)
    assert info["classes"]["names"] == ["ground", "sky", "trunk", "branch", "twig", "leaf"]
    assert info["palette"][5] == [34, 139, 34]


@pytest.mark.slow
def test_plain_zenoh_client_decodes_labels_and_stats_from_the_documented_schema():
    port = free_port()
    n = 30
    client = subprocess.Popen([PY, str(PLAIN), f"tcp/127.0.0.1:{port}", "robot1", "cam0", "4.5"], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pub = start_publisher(f"tcp/127.0.0.1:{port}", n, fps=15, wait_subscriber=10, hold=30)
    try:
        read_json_line(pub)
        assert read_json_line(pub)["matched"] is True
        out, err = client.communicate(timeout=30)
    finally:
        stop(pub)
    assert client.returncode == 0, err
    got = json.loads(out)
    assert got["imported_project"] == []
    expected = {f.seq: f for f in scene_frames(n)}
    assert len(got["labels"]) == n
    for seq, rec in got["labels"].items():
        f = expected[int(seq)]
        assert rec["sha256"] == sha(f.gt_labels)
        assert rec["dtype"] == "uint8" and rec["shape"] == [48, 64]
        assert rec["encoding"] == "image/png;arborseg.labels.u8"
        h = rec["header"]
        assert (h["schema"], h["width"], h["height"], h["classes"], h["model"]) == (1, 64, 48, "tree6/v1", "ground-truth")
    assert got["stats"], "at least one stats document in ~2 s of frames"
    doc = got["stats"][-1]["doc"]
    assert got["stats"][-1]["encoding"] == "application/json;arborseg.stats"
    assert doc["frames"] == n and doc["model"] == "ground-truth"
    assert doc["class_fractions"]["leaf"] == pytest.approx(float((expected[n - 1].gt_labels == 5).mean()))
    assert 5 < doc["fps"] < 40
    assert got["info"]["classes"]["names"][2] == "trunk"


def _run_config(tmp_path, port: int, frames: int, fps: float) -> str:
    cfg = tmp_path / "pub.toml"
    cfg.write_text(f"""
[graph]
source = "scene"
sinks = ["zenoh"]
[scene]
width = 64
height = 48
frames = {frames}
fps = {fps}
live = true
[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
labels_from = "gt"
""")
    return str(cfg)


@pytest.mark.slow
def test_publisher_survives_no_subscriber_and_a_subscriber_killed_and_restarted(tmp_path):
    port = free_port()
    fps = 15  # the edge runs until the test stops it
    pub = subprocess.Popen([PY, "-m", "edge.cli.main", "run", "--config", _run_config(tmp_path, port, 0, fps),
                            "--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pub_out, pub_err = Lines(pub.stdout), Lines(pub.stderr)
    try:
        time.sleep(1.0)  # frames go out to nobody
        first = subscribe_proc("--connect", f"tcp/127.0.0.1:{port}", "--duration", 30)
        Lines(first.stderr).wait_for(receiving_labels)
        flowing = time.monotonic()
        time.sleep(1.5)
        killed = time.monotonic()
        first.send_signal(signal.SIGKILL)  # the peer dies without saying goodbye
        first.wait(timeout=10)
        second = subscribe_proc("--connect", f"tcp/127.0.0.1:{port}", "--frames", 10, "--duration", 20)
        snap = finish(second)
    finally:
        out, err = interrupt(pub, pub_out, pub_err)
    assert pub.returncode == 0, err
    summary = json.loads(out)
    zen = summary["stages"]["zenoh"]
    # the publisher kept consuming: a loaded host may cost a frame or two (the newest frame wins)
    assert zen["frames"] + summary["drops"] == summary["frames"] and summary["drops"] <= 0.02 * summary["frames"]
    labels = snap["streams"]["labels"]
    assert labels["received"] >= 10
    # it joined after the first subscriber died: what it got was published since, at the pace of this run
    src_fps = summary["stages"]["scene"]["fps"]
    assert first_seq(labels) >= 0.8 * src_fps * (killed - flowing), (labels, src_fps, killed - flowing)


@pytest.mark.slow
def test_subscriber_reconnects_when_the_publisher_dies_and_returns():
    port = free_port()
    sub = subscribe_proc("--connect", f"tcp/127.0.0.1:{port}", "--duration", 40, "--frames", 1000)
    first = start_publisher(f"tcp/127.0.0.1:{port}", 400, fps=20, wait_subscriber=10)
    try:
        read_json_line(first)
        time.sleep(2.0)
        first.send_signal(signal.SIGKILL)
        first.communicate(timeout=10)
        time.sleep(0.5)
        second = start_publisher(f"tcp/127.0.0.1:{port}", 20, fps=20, wait_subscriber=10, hold=2)
        read_json_line(second)
        assert read_json_line(second)["matched"] is True, "the subscriber came back to the new publisher"
        stop(second)
    finally:
        sub.send_signal(signal.SIGINT)
        snap = finish(sub)
    labels = snap["streams"]["labels"]
    assert labels["seq_resets"] == 1, "seq went back to 0 once: the second publisher's frames arrived"
    assert labels["last_seq"] == 19
