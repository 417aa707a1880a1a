"""Fault tolerance end to end through the CLI: a camera that dies or hangs, a corrupt recording, SIGTERM.

The camera faults come from the 'flaky_scene' source (the analytic scene with a driver error and a
driver hang injected at chosen frames): there is no USB camera here to unplug.
"""
import json
import os
import signal
import socket
import subprocess
import time

import numpy as np
import pytest

from edge.recording import RecordingReader

from conftest import PY, ROOT, arborseg

# its figures or timing windows hold only with nothing beside it: `make test` runs it alone
pytestmark = pytest.mark.alone

SMALL = ["--set", "flaky_scene.width=32", "--set", "flaky_scene.height=24"]


def scene_frame(k, width=32, height=24):
    """Frame k of the analytic scene, rendered here as the reference."""
    from edge.stage import StageContext
    from edge.stages.scene import AnalyticSceneSource, SceneConfig

    src = AnalyticSceneSource(SceneConfig(width=width, height=height, frames=0))
    src.open(StageContext("ref"))
    src.k = k
    return src.read()


@pytest.mark.slow
def test_camera_that_dies_then_hangs_is_reopened_and_the_graph_resumes(tmp_path):
    out = tmp_path / "rec"
    p = arborseg("run", "--json", "--set", "graph.source=flaky_scene", "--set", "graph.stages=[]", "--set", "graph.reopen=always",
                 "--set", "graph.stall_s=0.5", "--set", 'graph.sinks=["recorder"]', "--set", f'recorder.out="{out}"',
                 "--set", "flaky_scene.frames=30", "--set", "flaky_scene.die_at=[5]",
                 "--set", "flaky_scene.stall_at=[12]", *SMALL, timeout=60)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    c = s["stages"]["flaky_scene"]["counters"]
    assert c["errors"] == 1 and c["stalls"] == 1 and c["reopens"] == 2 and c["gap_ms"] >= 0
    assert "source failed (OSError: injected fault: camera died before frame 5); reopening" in p.stderr
    assert "no frame for 0.5 s; reopening the source" in p.stderr
    # every frame arrived once, in order, and is the scene's frame of that number
    r = RecordingReader(out)
    frames = list(r)
    assert [f.frame.seq for f in frames] == list(range(30)) and s["stages"]["recorder"]["frames"] == 30
    for k in (4, 5, 12, 29):
        assert np.array_equal(frames[k].frame.rgb, scene_frame(k).rgb), k


@pytest.mark.slow
def test_without_reopen_the_same_fault_stops_the_graph(tmp_path):
    p = arborseg("run", "--set", "graph.source=flaky_scene", "--set", "graph.stages=[]", "--set", "graph.reopen=never",
                 "--set", 'graph.sinks=["null"]', "--set", "flaky_scene.frames=30", "--set", "flaky_scene.die_at=[5]",
                 *SMALL, timeout=60)
    assert p.returncode == 1
    assert "stage 'flaky_scene' failed: OSError: injected fault: camera died before frame 5" in p.stderr


@pytest.mark.slow
def test_watchdog_pings_stop_during_a_hang_and_resume_after_the_reopen(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.2)
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="150000")
    proc = subprocess.Popen([PY, "-m", "edge.cli.main", "run", "--quiet", "--set", "graph.source=flaky_scene", "--set", "graph.stages=[]",
                             "--set", "graph.reopen=always", "--set", "graph.stall_s=0.8", "--set", 'graph.sinks=["null"]',
                             "--set", "flaky_scene.frames=40", "--set", "flaky_scene.fps=25",
                             "--set", "flaky_scene.stall_at=[15]", *SMALL], cwd=ROOT, env=env,
                            stderr=subprocess.PIPE, text=True)
    msgs = []
    deadline = time.monotonic() + 30
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            msgs.append((time.monotonic(), sock.recv(4096).decode()))
        except socket.timeout:
            pass
    proc.wait(10)
    assert proc.returncode == 0, proc.stderr.read()
    pings = [(t, int(m.split("STATUS=")[1].split()[0])) for t, m in msgs if m.startswith("WATCHDOG=1")]
    before = [n for _, n in pings if n <= 15]
    after = [n for _, n in pings if n > 15]
    assert before and after, pings
    # the longest silence between pings spans the hang (0.8 s stall timeout), not the normal cadence
    gaps = [(b[0] - a[0], a[1], b[1]) for a, b in zip(pings, pings[1:])]
    widest = max(gaps)
    assert widest[1] <= 15 < widest[2], gaps


def record_scene(out, frames, size=("32", "24")):
    p = arborseg("record", "--source", "scene", "--out", out, "--quiet", "--set", f"scene.frames={frames}",
                 "--set", f"scene.width={size[0]}", "--set", f"scene.height={size[1]}")
    assert p.returncode == 0, p.stderr


@pytest.mark.slow
def test_corrupt_frames_in_a_recording_are_skipped_counted_and_reported(tmp_path):
    rec = tmp_path / "rec"
    record_scene(rec, 6)
    png = rec / "depth" / "000002.png"
    png.write_bytes(png.read_bytes()[:40])  # truncated mid-file
    idx = rec / "frames.jsonl"
    lines = idx.read_text().splitlines()
    lines[4] = lines[4][: len(lines[4]) // 2]  # frame 4's index line cut in half
    idx.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    p = arborseg("run", "--set", "graph.source=recorded", "--set", "graph.stages=[]", "--set", 'graph.sinks=["recorder"]',
                 "--set", f'recorded.path="{rec}"', "--set", "recorded.skip_bad=true",
                 "--set", f'recorder.out="{out}"', "--set", "graph.mode=sequential")
    assert p.returncode == 0, p.stderr
    # reported: a warning naming each bad frame, and the count in the stats table
    assert "depth/000002.png: truncated PNG" in p.stderr
    assert "frames.jsonl:5: bad index line" in p.stderr
    assert "bad_frames=2" in p.stdout and "total: 4 frames" in p.stdout
    # skipped: the good frames pass unchanged
    got = [f.frame.rgb for f in RecordingReader(out)]
    assert len(got) == 4
    for g, k in zip(got, (0, 1, 3, 5)):
        assert np.array_equal(g, scene_frame(k).rgb), k


@pytest.mark.slow
def test_sigterm_while_recording_at_full_speed_leaves_only_complete_frames(tmp_path):
    for attempt, wait_for in enumerate((3, 12)):
        out = tmp_path / f"rec{attempt}"
        proc = subprocess.Popen([PY, "-m", "edge.cli.main", "record", "--source", "scene", "--out", str(out), "--json",
                                 "--set", "scene.frames=0", "--set", "scene.width=64", "--set", "scene.height=48"],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        idx = out / "frames.jsonl"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (idx.exists() and idx.read_bytes().count(b"\n") >= wait_for):
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
        assert proc.returncode == 0, stderr
        n = json.loads(stdout)["stages"]["record_out"]["frames"]
        r = RecordingReader(out)
        frames = list(r)
        assert not r.torn_tail and not r.bad and len(frames) == n >= wait_for
        assert [f.frame.seq for f in frames] == list(range(n))
        for k in (0, n - 1):  # the first and the last frame read back exactly
            ref = scene_frame(k, 64, 48)
            assert np.array_equal(frames[k].frame.rgb, ref.rgb) and np.array_equal(frames[k].frame.gt_labels, ref.gt_labels)
        # no partial file: nothing half-written, no frame file without its index line
        for d in ("rgb", "depth", "labels"):
            names = sorted(os.listdir(out / d))
            assert names == [f"{k:06d}.png" for k in range(n)], (d, names[-3:])
