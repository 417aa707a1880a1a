"""The oakd source without a device: real depthai 3 objects, host-only pipelines.

What cannot exist here is the USB camera itself. Where a test needs "a device", a
host-only depthai pipeline whose ThreadedHostNode plays the camera stands in for it, at
the hardware boundary only (the UsbBackend's find/open); everything behind that boundary
(queues, Sync, RecordMessage/ReplayMessage, calibration, conversion, runner) is real.
"""
import datetime
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("DEPTHAI_LEVEL", "error")
dai = pytest.importorskip("depthai")

from conftest import PY, ROOT, arborseg  # noqa: E402
from edge.cameras import oakd_convert as conv  # noqa: E402
from edge.cameras import oakd_device as dev  # noqa: E402
from edge.cameras.clock import timedelta_ns  # noqa: E402
from edge.frame import Intrinsics  # noqa: E402
from edge.recording import open_recording  # noqa: E402
from edge.runner import Graph, GraphOptions, GraphRunner  # noqa: E402
from edge.stage import StageContext  # noqa: E402
from edge.stages.oakd import OakdConfig, OakdSource  # noqa: E402
from edge.stages.recorder import RecorderConfig, RecorderSink  # noqa: E402

W, H = 64, 48
# IMU axes -> camera axes of our stand-in device: IMU x = camera y, IMU y = camera x, IMU z = -camera z
R_IMU_TO_CAM = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]
# at rest the accelerometer reads +9.81 along "up"; camera up is -y, i.e. IMU -x
ACCEL_AT_REST = (-9.81, 0.0, 0.0)


def calibration(width=1280, height=800, imu=True):
    c = dai.CalibrationHandler()
    c.setCameraIntrinsics(dai.CameraBoardSocket.CAM_A, [[800.0, 0, 639.5], [0, 800.0, 399.5], [0, 0, 1]], width, height)
    if imu:
        c.setImuExtrinsics(dai.CameraBoardSocket.CAM_A, R_IMU_TO_CAM, [0.0, 0.0, 0.0])
    return c


def scene_frame(k):
    """Deterministic colour (BGR) and depth (uint16 mm, some zeros) for frame k."""
    rng = np.random.default_rng(k)
    bgr = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    mm = (500 + 37 * k + np.arange(W)[None, :] * 11 + np.arange(H)[:, None] * 3).astype(np.uint16)
    mm[rng.random((H, W)) < 0.1] = 0
    return bgr, mm


def img(arr, kind, t, seq):
    f = dai.ImgFrame()
    f.setCvFrame(arr, kind)
    f.setTimestamp(t)
    f.setSequenceNum(seq)
    return f


def imu_msg(accel, t):
    rep = dai.IMUReportAccelerometer()
    rep.x, rep.y, rep.z = accel
    ts = dai.Timestamp()
    ns = timedelta_ns(t)
    ts.sec, ts.nsec = ns // 10**9, ns % 10**9
    rep.timestamp = ts
    pkt = dai.IMUPacket()
    pkt.acceleroMeter = rep
    m = dai.IMUData()
    m.packets = [pkt]
    m.setTimestamp(t)
    return m


class FakeCamera(dai.node.ThreadedHostNode):
    """Stands in for the OAK's Camera/StereoDepth/IMU nodes (host-only: no USB device here)."""

    def __init__(self):
        super().__init__()
        self.rgb = self.createOutput()
        self.depth = self.createOutput()
        self.imu = self.createOutput()
        self.frames, self.fps, self.first, self.done = 10, 30.0, 0, False

    def run(self):
        for i in range(self.first, self.first + self.frames):
            if not self.isRunning():
                break
            t = datetime.timedelta(microseconds=time.monotonic_ns() // 1000)
            bgr, mm = scene_frame(i)
            self.imu.send(imu_msg(ACCEL_AT_REST, t))
            self.rgb.send(img(bgr, dai.ImgFrame.Type.BGR888i, t, i))
            self.depth.send(img(mm, dai.ImgFrame.Type.RAW16, t, i))
            time.sleep(1.0 / self.fps)
        self.done = True


def record_session(directory: Path, frames=10, fps=30.0):
    """A recorded OAK session made the way the live source makes one (RecordMessage -> MCAP)."""
    p = dai.Pipeline(False)
    cam = p.create(FakeCamera)
    cam.frames, cam.fps = frames, fps
    dev.write_session_info(directory, calibration(), width=W, height=H, fps=fps)
    dev.add_mcap_recorders(p, {"rgb": cam.rgb, "depth": cam.depth, "imu": cam.imu}, directory)
    p.start()
    deadline = time.monotonic() + 30
    while not cam.done and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.2)  # let the recorders write the last messages
    p.stop()
    p.wait()
    assert cam.done


# -- pure conversion with real message objects ---------------------------------------------
def test_intrinsics_from_calibration_scale_to_output():
    intr = conv.intrinsics_from_calibration(calibration(1280, 800), 640, 400)
    assert intr == Intrinsics(fx=400.0, fy=400.0, cx=pytest.approx(319.75), cy=pytest.approx(199.75), width=640, height=400)
    intr = conv.intrinsics_from_calibration(calibration(1280, 800), W, H)  # 4:3 from 16:10: crop keeps aspect
    assert intr.width == W and intr.height == H and intr.fx == pytest.approx(intr.fy)


def test_intrinsics_missing_camera_is_a_clear_error():
    with pytest.raises((ValueError, RuntimeError)):
        conv.intrinsics_from_calibration(dai.CalibrationHandler(), 640, 400)


def test_frame_from_real_messages_converts_units_colour_and_gravity():
    bgr, mm = scene_frame(3)
    t = datetime.timedelta(seconds=12.5)
    rgb_msg = img(bgr, dai.ImgFrame.Type.BGR888i, t, 3)
    depth_msg = img(mm, dai.ImgFrame.Type.RAW16, t, 3)
    intr = conv.intrinsics_from_calibration(calibration(), W, H)
    from edge.cameras.gravity import GravityFilter

    g = GravityFilter(0.5, conv.imu_rotation_from_calibration(calibration()))
    for t_ns, a in conv.accel_samples([imu_msg(ACCEL_AT_REST, t)]):
        assert t_ns == 12_500_000_000
        g.update(a, t_ns)
    f = conv.frame_from_messages(rgb_msg, depth_msg, intr, seq=7, source_id="oak", t_capture_ns=1, t_wall_ns=2,
                                 gravity=g.gravity)
    assert f.rgb.shape == (H, W, 3) and np.array_equal(f.rgb, bgr[..., ::-1])
    valid = mm > 0
    assert np.array_equal(np.isnan(f.depth), ~valid)
    assert np.allclose(f.depth[valid], mm[valid] / 1000.0, atol=1e-7)
    assert np.allclose(f.gravity, [0, 1, 0])  # a level camera: gravity along +y (down)
    assert f.seq == 7 and f.source_id == "oak"


def test_depth_range_and_wrong_depth_type():
    mm = np.array([[0, 100, 1000], [5000, 20000, 65535]], dtype=np.uint16)
    d = conv.depth_from_imgframe(img(mm, dai.ImgFrame.Type.RAW16, datetime.timedelta(0), 0), min_m=0.2, max_m=15.0)
    assert np.isnan(d[0, 0]) and np.isnan(d[0, 1]) and d[0, 2] == np.float32(1.0) and d[1, 0] == np.float32(5.0)
    assert np.isnan(d[1, 1]) and np.isnan(d[1, 2])
    with pytest.raises(ValueError, match="RAW16"):
        conv.depth_from_imgframe(img(np.zeros((4, 4, 3), np.uint8), dai.ImgFrame.Type.BGR888i, datetime.timedelta(0), 0))


def test_rgb_from_other_colour_types():
    bgr, _ = scene_frame(1)
    for kind in (dai.ImgFrame.Type.RGB888i, dai.ImgFrame.Type.BGR888p, dai.ImgFrame.Type.RGB888p):
        assert np.array_equal(conv.rgb_from_imgframe(img(bgr, kind, datetime.timedelta(0), 0)), bgr[..., ::-1])


def test_rgb_of_another_size_is_resampled_to_the_depth_grid():
    big = np.zeros((H * 2, W * 2, 3), np.uint8)
    big[:, :, 2] = 200  # red in BGR
    _, mm = scene_frame(0)
    intr = conv.intrinsics_from_calibration(calibration(), W, H)
    f = conv.frame_from_messages(img(big, dai.ImgFrame.Type.BGR888i, datetime.timedelta(0), 0),
                                 img(mm, dai.ImgFrame.Type.RAW16, datetime.timedelta(0), 0), intr,
                                 seq=0, source_id="s", t_capture_ns=0, t_wall_ns=0)
    assert f.rgb.shape == (H, W, 3) and np.all(f.rgb[..., 0] == 200) and np.all(f.rgb[..., 1:] == 0)


def test_no_imu_calibration_gives_none():
    assert conv.imu_rotation_from_calibration(calibration(imu=False)) is None
    assert np.allclose(conv.imu_rotation_from_calibration(calibration()), R_IMU_TO_CAM)


# -- MCAP record -> replay through the source, no device ---------------------------------
class Counter:
    def __init__(self):
        self.counts = {}

    def __call__(self, key, n=1):
        self.counts[key] = self.counts.get(key, 0) + n


def run_source(source, out_dir, mode="sequential", **opts):
    sink = RecorderSink(RecorderConfig(out=str(out_dir)))
    runner = GraphRunner(Graph(source=("oakd", source), sinks=[("rec", sink)]), GraphOptions(mode=mode, **opts))
    return runner.run()


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("oak") / "session"
    record_session(d, frames=12)
    return d


def test_recorded_session_has_mcap_calibration_and_info(session):
    names = sorted(p.name for p in session.iterdir())
    assert names == ["calibration.json", "depth.mcap", "imu.mcap", "rgb.mcap", "session.json"]
    info = json.loads((session / "session.json").read_text())
    assert (info["width"], info["height"], info["fps"], info["format"]) == (W, H, 30.0, "arborseg-oakd-mcap")
    assert all((session / f"{s}.mcap").stat().st_size > 1000 for s in ("rgb", "depth", "imu"))


def test_replay_through_depthai_reproduces_the_recorded_frames(session, tmp_path):
    src = OakdSource(OakdConfig(replay=str(session), min_depth_m=0.0))
    assert src.live is False  # a replay is lossless
    summary = run_source(src, tmp_path / "rec")
    rec = open_recording(tmp_path / "rec")
    # depthai's replay may cut the last groups when its streams end (two on a loaded machine), and a
    # busy machine can lose a pair inside depthai's queue, counted; what arrives is in order, whole
    idx = [fake_index(rec.load(i).frame, 12) for i in range(len(rec))]
    assert idx[0] == 0 and idx == sorted(set(idx)), idx
    skipped = idx[-1] + 1 - len(idx)
    assert summary["stages"]["oakd"]["counters"].get("skipped_frames", 0) == skipped
    assert 10 <= len(rec) + skipped <= 12 and summary["frames"] == len(rec)
    intr = conv.intrinsics_from_calibration(calibration(), W, H)
    for i in range(len(rec)):
        f = rec.load(i).frame
        bgr, mm = scene_frame(idx[i])
        assert f.seq == i
        assert np.array_equal(f.rgb, bgr[..., ::-1])
        valid = mm > 0
        assert np.array_equal(np.isnan(f.depth), ~valid)
        assert np.allclose(f.depth[valid], mm[valid] / 1000.0, atol=1e-6)
        assert np.allclose(f.gravity, [0, 1, 0], atol=1e-6)
        assert f.intrinsics.fx == pytest.approx(intr.fx) and f.intrinsics.cx == pytest.approx(intr.cx)
    walls = [rec.load(i).frame.t_wall_ns for i in range(len(rec))]
    assert all(b > a for a, b in zip(walls, walls[1:]))
    assert abs(walls[0] - time.time_ns()) < 600e9  # recorded wall time, recovered from session.json


def test_replay_of_a_missing_or_incomplete_session_names_the_file(tmp_path):
    src = OakdSource(OakdConfig(replay=str(tmp_path / "nope")))
    with pytest.raises(FileNotFoundError, match="nope"):
        src.open(StageContext(name="oakd"))
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "session.json").write_text(json.dumps({"format": "arborseg-oakd-mcap", "width": 8, "height": 8, "fps": 1}))
    with pytest.raises(FileNotFoundError, match="rgb.mcap"):
        OakdSource(OakdConfig(replay=str(tmp_path / "s"))).open(StageContext(name="oakd"))


# -- unplug / replug with a stand-in device -------------------------------------------------
class StandInBackend:
    """The USB boundary, replaced: find() answers like getAllAvailableDevices, open() builds a
    host-only pipeline whose FakeCamera 'unplugs' (stops) after a few frames."""

    def __init__(self, frames_per_session=(5, 5), absent_polls=2):
        self.sessions = list(frames_per_session)
        self.absent = absent_polls
        self.opened = 0
        self.finds = 0
        self.first = 0

    def find(self, device_id):
        self.finds += 1
        if self.opened and self.absent > 0:  # unplugged for a while
            self.absent -= 1
            return None
        return dai.DeviceInfo("14442C10D13EABCE00") if self.sessions else None

    def open(self, info, cfg):
        frames = self.sessions.pop(0)
        p = dai.Pipeline(False)
        cam = p.create(FakeCamera)
        cam.frames, cam.fps, cam.first = frames, cfg.fps, self.first
        self.first += frames
        queue = dev._add_sync(p, cfg.fps, cam.rgb, cam.depth)
        imu_q = cam.imu.createOutputQueue(maxSize=64, blocking=False)
        p.start()
        self.opened += 1
        return dev.OakStreams(pipeline=p, sync_queue=queue, imu_queue=imu_q, calibration=calibration(),
                              platform="stand-in", meta={"width": W, "height": H, "fps": cfg.fps})


def fake_index(frame, frames=40):
    """Which FakeCamera frame this is (its colour is unique per index)."""
    for i in range(frames):
        if np.array_equal(frame.rgb, scene_frame(i)[0][..., ::-1]):
            return i
    raise AssertionError("unknown frame")


@pytest.mark.slow
def test_unplug_reconnects_with_backoff_and_counts_the_gap(tmp_path):
    backend = StandInBackend(frames_per_session=(6, 10), absent_polls=2)
    cfg = OakdConfig(fps=30.0, frame_timeout_s=0.5, backoff_initial_s=0.05, backoff_max_s=0.2,
                     reconnect_timeout_s=20.0, min_depth_m=0.0)
    src = OakdSource(cfg, backend=backend)
    counts = Counter()
    src.open(StageContext(name="oakd", count=counts))
    frames = []
    while True:  # read through the unplug until three frames of the second session have arrived
        f = src.read()
        assert f is not None
        frames.append(f)
        if sum(fake_index(x) >= 6 for x in frames) >= 3:
            break
    src.close()
    assert backend.opened == 2  # first session, then the reconnect
    assert counts.counts["device_lost"] == 1 and counts.counts["reconnects"] == 1
    assert backend.finds >= 4  # the probe was polled (with backoff) while the device was away
    idx = [fake_index(f) for f in frames]
    assert idx == sorted(idx) and idx[0] < 6 and idx[-1] >= 6  # frames resume after the gap, in order
    assert [f.seq for f in frames] == list(range(len(frames)))  # seq continues across the reconnect
    caps = [f.t_capture_ns for f in frames]
    assert all(b > a for a, b in zip(caps, caps[1:]))
    k = next(i for i, x in enumerate(idx) if x >= 6)
    gap = caps[k] - caps[k - 1]
    # the gap is at least the loss-detection timeout plus two backoff waits, and it is what got counted
    assert gap >= (0.5 + 0.05 + 0.1) * 1e9
    assert counts.counts["gap_ms"] == int(gap / 1e6)
    assert counts.counts["gap_frames"] == round(gap * 30.0 / 1e9) - 1


def test_frames_the_host_queue_let_go_are_counted(tmp_path):
    """A reader that falls behind the camera gets its newest pairs (depthai's queue keeps four) and the
    count of the colour frames it never saw, from the device's frame numbers."""
    backend = StandInBackend(frames_per_session=(30,), absent_polls=0)
    src = OakdSource(OakdConfig(fps=30.0, min_depth_m=0.0, frame_timeout_s=2.0), backend=backend)
    counts = Counter()
    src.open(StageContext(name="oakd", count=counts))
    frames = [src.read()]
    time.sleep(0.5)  # about 15 frames made meanwhile
    frames += [src.read() for _ in range(6)]
    src.close()
    idx = [fake_index(f) for f in frames]
    assert idx == sorted(set(idx)), idx
    skipped = idx[-1] - idx[0] + 1 - len(idx)
    assert skipped >= 5, idx
    assert counts.counts["skipped_frames"] == skipped
    assert [f.seq for f in frames] == list(range(len(frames)))


@pytest.mark.slow
def test_device_that_never_returns_fails_after_reconnect_timeout():
    backend = StandInBackend(frames_per_session=(3,), absent_polls=10**6)
    cfg = OakdConfig(fps=30.0, frame_timeout_s=0.3, backoff_initial_s=0.05, backoff_max_s=0.1, reconnect_timeout_s=0.5)
    src = OakdSource(cfg, backend=backend)
    src.open(StageContext(name="oakd"))
    for _ in range(3):
        assert src.read() is not None
    with pytest.raises(dev.NoDeviceError, match="did not come back"):
        src.read()
    src.close()


def test_live_timestamps_are_host_monotonic(tmp_path):
    backend = StandInBackend(frames_per_session=(4,), absent_polls=0)
    src = OakdSource(OakdConfig(fps=30.0, min_depth_m=0.0), backend=backend)
    counts = Counter()
    src.open(StageContext(name="oakd", count=counts))
    before = time.monotonic_ns()
    f = src.read()
    after = time.monotonic_ns()
    src.close()
    assert src.live is True
    # the stand-in stamps messages on the host steady clock, as depthai's time sync does:
    # t_capture is that stamp (microsecond resolution), not the time read() returned
    assert f.t_capture_ns % 1000 == 0 and f.t_capture_ns <= after
    assert "unsynced_timestamps" not in counts.counts


# -- the CLI without a device -----------------------------------------------------------------
@pytest.mark.slow
def test_record_oakd_without_device_fails_fast_and_clearly(tmp_path):
    t = time.monotonic()
    p = arborseg("record", "--source", "oakd", "--out", tmp_path / "rec", timeout=10,
                 env={"DEPTHAI_LEVEL": "error"})
    elapsed = time.monotonic() - t
    assert p.returncode != 0
    assert "no OAK device found" in p.stderr and "arborseg probe" in p.stderr
    assert "Traceback" not in p.stderr
    print(f"record --source oakd with no device: exit {p.returncode} after {elapsed:.2f} s")


@pytest.mark.slow
def test_record_replayed_oak_session_and_sigterm_closes_cleanly(tmp_path):
    sess = tmp_path / "long"
    record_session(sess, frames=90, fps=30.0)  # 3 s of replay, paced by depthai
    out = tmp_path / "rec"
    proc = subprocess.Popen([PY, "-m", "edge.cli.main", "-v", "record", "--source", "oakd", "--out", str(out),
                             "--set", f"oakd.replay=\"{sess}\""], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "DEPTHAI_LEVEL": "error"})
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(list((out / "rgb").glob("*.png")) if (out / "rgb").is_dir() else []) < 3:
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "oakd: pipeline stopped, device closed" in stderr
    rec = open_recording(out)
    assert 3 <= len(rec) < 90  # stopped part-way, and what was recorded is complete and readable
    # depthai paces the replay at the recording's 30 Hz; what its queue let go while this machine was
    # busy is missing from the recording and counted, and every frame recorded is a replayed one, whole
    idx = [fake_index(rec.load(i).frame, 90) for i in range(len(rec))]
    assert idx[0] == 0 and idx == sorted(set(idx)), idx
    skipped = idx[-1] + 1 - len(idx)
    counted = re.search(r"skipped_frames=(\d+)", stderr)
    assert (int(counted.group(1)) if counted else 0) >= skipped, (idx, stderr)
