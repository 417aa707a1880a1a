"""The kinect2 source with a fake pylibfreenect2 module.

pylibfreenect2 only builds against an installed libfreenect2, and a Kinect v2 needs a USB 3
port: neither exists here. The FAKE is the pylibfreenect2 module itself (the hardware
boundary), put into sys.modules; it hands out what libfreenect2's Registration produces
(undistorted float32 mm depth and BGRX colour on the 512x424 grid), made from the analytic
test scene. Everything on our side of that boundary (import, device handling, timestamp
mapping, conversion, runner, recorder) is the real code.
"""
import math
import sys
import types

import numpy as np
import pytest

from conftest import arborseg
from edge.cameras.kinect2_convert import HEIGHT, WIDTH, frame_from_registration, intrinsics_from_ir_params
from edge.frame import Intrinsics
from edge.recording import open_recording
from edge.runner import Graph, GraphOptions, GraphRunner
from edge.stage import StageContext
from edge.stages.kinect2 import Kinect2Config, Kinect2Source
from edge.stages.recorder import RecorderConfig, RecorderSink
from edge.synthetic import camera_pose, render

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

IR = types.SimpleNamespace(fx=365.5, fy=365.5, cx=257.3, cy=206.9)


def scene(k):
    intr = Intrinsics(IR.fx, IR.fy, IR.cx, IR.cy, WIDTH, HEIGHT)
    rgb, depth, _ = render(intr, camera_pose(3.0, 0.3 * k, 1.5))
    mm = np.where(np.isfinite(depth), np.round(depth * 1000), 0).astype(np.float32)
    bgrx = np.concatenate([rgb[..., ::-1], np.zeros((HEIGHT, WIDTH, 1), np.uint8)], axis=2)
    return mm, bgrx, rgb


def fake_freenect2(frames=3, serials=("011054343347",), start_ticks=4_294_960_000):
    """A stand-in for the pylibfreenect2 module (see the module docstring)."""
    fn = types.ModuleType("pylibfreenect2")
    fn.__version__ = "0.1.4-fake"
    state = types.SimpleNamespace(k=0, started=False, stopped=False, closed=False, released=0, pipeline=None)

    class FrameType:
        Color, Ir, Depth = 1, 2, 4

    class Frame:
        def __init__(self, width, height, bpp):
            self.width, self.height, self.bpp = width, height, bpp
            self.data = np.zeros((height, width, bpp), np.uint8)
            self.timestamp = 0

        def asarray(self, dtype):
            return self.data.view(np.float32)[..., 0] if dtype == np.float32 else self.data

    class SyncMultiFrameListener:
        def __init__(self, types_):
            assert types_ == FrameType.Color | FrameType.Ir | FrameType.Depth

        def hasNewFrame(self):
            return state.started and not state.stopped and state.k < frames

        def waitForNewFrame(self):
            assert self.hasNewFrame(), "waitForNewFrame() without a frame would block forever"
            mm, bgrx, _ = scene(state.k)
            depth = Frame(WIDTH, HEIGHT, 4)
            depth.data = mm[..., None].view(np.uint8)  # raw (distorted) depth; registration undistorts
            # a 0.1 ms tick uint32 counter at 30 fps, wrapping around during the test
            depth.timestamp = (start_ticks + state.k * 333) % 2**32
            color = Frame(1920, 1080, 4)
            color.k = state.k
            state.k += 1
            return {"color": color, "depth": depth, "ir": Frame(WIDTH, HEIGHT, 4)}

        def release(self, frames_):
            state.released += 1

    class Registration:
        def __init__(self, ir, color):
            assert ir is IR

        def apply(self, color, depth, undistorted, registered):
            mm, bgrx, _ = scene(color.k)
            undistorted.data = mm[..., None].view(np.uint8).copy()
            registered.data = bgrx.copy()

    class Device:
        def setColorFrameListener(self, l):
            self.listener = l

        def setIrAndDepthFrameListener(self, l):
            pass

        def start(self):
            state.started = True

        def stop(self):
            state.stopped = True

        def close(self):
            state.closed = True

        def getIrCameraParams(self):
            return IR

        def getColorCameraParams(self):
            return object()

    class Freenect2:
        def enumerateDevices(self):
            return len(serials)

        def getDeviceSerialNumber(self, i):
            return serials[i].encode()

        def openDevice(self, serial, pipeline=None):
            state.pipeline = pipeline
            return Device()

    class CpuPacketPipeline:
        pass

    for name, obj in list(locals().items()):
        if isinstance(obj, type):
            setattr(fn, name, obj)
    fn.state = state
    return fn


def test_frame_from_registration_units_colour_and_intrinsics():
    mm, bgrx, rgb = scene(0)
    intr = intrinsics_from_ir_params(IR)
    assert (intr.width, intr.height, intr.fx, intr.cx) == (512, 424, 365.5, 257.3)
    f = frame_from_registration(mm, bgrx, intr, seq=1, source_id="k", t_capture_ns=5, t_wall_ns=6,
                                gravity=(0, 1, 0), min_depth_m=0.5, max_depth_m=8.0)
    assert np.array_equal(f.rgb, rgb)
    ok = (mm >= 500) & (mm <= 8000)
    assert ok.sum() > 1000 and np.array_equal(np.isfinite(f.depth), ok)
    assert np.allclose(f.depth[ok], mm[ok] / 1000.0, atol=1e-6)


def test_frame_from_registration_rejects_wrong_shapes():
    mm, bgrx, _ = scene(0)
    intr = intrinsics_from_ir_params(IR)
    with pytest.raises(ValueError, match="424x512"):
        frame_from_registration(mm[:, :500], bgrx, intr, seq=0, source_id="k", t_capture_ns=0, t_wall_ns=0)
    with pytest.raises(ValueError, match="BGRX"):
        frame_from_registration(mm, bgrx[..., :3], intr, seq=0, source_id="k", t_capture_ns=0, t_wall_ns=0)


def test_missing_library_gives_install_instructions(monkeypatch):
    monkeypatch.setitem(sys.modules, "pylibfreenect2", None)  # import fails as when not installed
    src = Kinect2Source(Kinect2Config())
    from edge.cameras.kinect2_device import Kinect2Unavailable

    with pytest.raises(Kinect2Unavailable, match="build-libfreenect2.sh") as e:
        src.open(StageContext(name="kinect2"))
    assert "pip install -e '.[kinect]'" in str(e.value)


def test_record_kinect2_without_library_fails_fast_with_instructions(tmp_path):
    p = arborseg("record", "--source", "kinect2", "--out", tmp_path / "rec", timeout=10)
    assert p.returncode != 0
    assert "pylibfreenect2" in p.stderr and "deploy/build-libfreenect2.sh" in p.stderr
    assert not (tmp_path / "rec").exists() or not any((tmp_path / "rec").glob("rgb/*.png"))


@pytest.mark.slow
def test_kinect2_through_the_runner_with_fake_library(monkeypatch, tmp_path):
    fn = fake_freenect2(frames=4)
    monkeypatch.setitem(sys.modules, "pylibfreenect2", fn)
    src = Kinect2Source(Kinect2Config(mount_pitch_deg=10.0, frame_timeout_s=0.3))
    assert src.live is True
    sink = RecorderSink(RecorderConfig(out=str(tmp_path / "rec")))
    with pytest.raises(Exception, match="no frame from 011054343347"):
        # 4 frames, then the fake stops delivering: the source must fail, not hang
        GraphRunner(Graph(source=("kinect2", src), sinks=[("rec", sink)]), GraphOptions(mode="sequential")).run()
    assert fn.state.stopped and fn.state.closed and fn.state.released == 4
    assert isinstance(fn.state.pipeline, fn.CpuPacketPipeline)
    rec = open_recording(tmp_path / "rec")
    assert len(rec) == 4
    for i in range(4):
        f = rec.load(i).frame
        mm, _, rgb = scene(i)
        assert f.shape == (424, 512) and np.array_equal(f.rgb, rgb)
        ok = (mm >= 500) & (mm <= 8000)
        assert np.allclose(f.depth[ok], mm[ok] / 1000.0, atol=1e-3)  # recording stores 16-bit depth
        p = math.radians(10.0)
        assert np.allclose(f.gravity, [0, math.cos(p), -math.sin(p)])
        assert f.intrinsics.fx == pytest.approx(365.5)


@pytest.mark.slow
def test_kinect2_device_timestamps_map_to_host_time_across_wrap(monkeypatch):
    import time

    fn = fake_freenect2(frames=3, start_ticks=2**32 - 400)  # wraps between frame 1 and 2
    monkeypatch.setitem(sys.modules, "pylibfreenect2", fn)
    src = Kinect2Source(Kinect2Config())
    src.open(StageContext(name="kinect2"))
    t0 = time.monotonic_ns()
    frames = [src.read() for _ in range(3)]
    src.close()
    caps = [f.t_capture_ns for f in frames]
    # the first frame has no earlier witness: its capture time is its receipt, after t0
    assert t0 <= caps[0] and all(c <= time.monotonic_ns() for c in caps)
    # mapped through DeviceClock (its maths is tested in test_camera_math): never backwards across the wrap
    assert all(b > a for a, b in zip(caps, caps[1:]))
    assert src.clock.resets == 0  # the wrap was unwrapped, not taken for a device restart
    assert fn.state.closed


def test_serial_not_found_names_the_connected_ones(monkeypatch):
    monkeypatch.setitem(sys.modules, "pylibfreenect2", fake_freenect2(serials=("A1", "B2")))
    with pytest.raises(Exception, match="'C3'.*A1, B2"):
        Kinect2Source(Kinect2Config(serial="C3")).open(StageContext(name="kinect2"))


def test_no_kinect_connected(monkeypatch):
    monkeypatch.setitem(sys.modules, "pylibfreenect2", fake_freenect2(serials=()))
    with pytest.raises(Exception, match="no Kinect v2 found"):
        Kinect2Source(Kinect2Config()).open(StageContext(name="kinect2"))


def test_build_script_parses_and_explains_itself():
    import subprocess

    from conftest import ROOT

    script = ROOT / "deploy" / "build-libfreenect2.sh"
    assert subprocess.run(["bash", "-n", str(script)], timeout=10).returncode == 0
    h = subprocess.run(["bash", str(script), "--help"], capture_output=True, text=True, timeout=10)
    assert h.returncode == 0 and "--prefix" in h.stdout and "pylibfreenect2" in h.stdout
    bad = subprocess.run(["bash", str(script), "--bogus"], capture_output=True, text=True, timeout=10)
    assert bad.returncode == 2 and "unknown option: --bogus" in bad.stderr
