import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from edge.recording import RecordingError, RecordingReader, RecordingWriter, TumReader, open_recording
from edge.recording.codec import depth_to_png16, png16_to_depth

from conftest import PY, ROOT

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


def write_rec(path, frames, **kw):
    with RecordingWriter(path, frames[0].intrinsics, **kw) as w:
        for f in frames:
            w.write(f, pred=f.gt_labels[::-1].copy() if f.gt_labels is not None else None)


def test_round_trip_is_bit_exact(tmp_path, frame_factory):
    frames = [frame_factory(i) for i in range(5)]
    write_rec(tmp_path / "r", frames)
    r = RecordingReader(tmp_path / "r")
    assert len(r) == 5 and r.intrinsics == frames[0].intrinsics
    for f, rec in zip(frames, r):
        g = rec.frame
        assert g.seq == f.seq and g.t_capture_ns == f.t_capture_ns and g.t_wall_ns == f.t_wall_ns
        assert np.array_equal(g.rgb, f.rgb)
        assert g.depth.dtype == np.float32
        assert np.array_equal(g.depth, f.depth, equal_nan=True)  # bit-exact, NaN where invalid
        assert np.array_equal(g.gt_labels, f.gt_labels)
        assert np.array_equal(rec.pred, f.gt_labels[::-1])
        assert g.gravity.tolist() == f.gravity.tolist() and g.camera_height == f.camera_height
    # and a second generation is identical byte for byte
    write_rec(tmp_path / "r2", [rec.frame for rec in RecordingReader(tmp_path / "r")])
    for sub in ("rgb", "depth", "labels"):
        for name in sorted(os.listdir(tmp_path / "r" / sub)):
            assert (tmp_path / "r" / sub / name).read_bytes() == (tmp_path / "r2" / sub / name).read_bytes()


def test_png_encoding_uses_one_row_filter_per_kind_and_beats_libpngs_defaults(frame_factory):
    from edge.recording.codec import decode_png, encode_png

    labels = frame_factory(0).gt_labels
    ours = encode_png(labels, 1)
    assert np.array_equal(decode_png(ours, "labels", kind="label8"), labels)
    ok, default = cv2.imencode(".png", labels, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    # the same image at the same level: libdeflate's stream is another one, and smaller
    assert ok and ours != default.tobytes() and len(ours) < len(default)
    depth = depth_to_png16(frame_factory(0).depth, 1000.0)
    assert np.array_equal(decode_png(encode_png(depth, 1), "depth", kind="depth16"), depth)
    # row filters, read from the decompressed IDAT: labels and depth use "up" (2) on every row;
    # libpng's default search mixes types row by row
    assert set(png_row_filters(ours, labels.shape)) == {2}
    assert set(png_row_filters(encode_png(depth, 1), depth.shape, 2)) == {2}
    ok, searched = cv2.imencode(".png", depth, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    assert len(set(png_row_filters(searched.tobytes(), depth.shape, 2))) > 1


def test_png_encoding_round_trips_every_kind_shape_and_level():
    from edge.frame import FrameError
    from edge.recording.codec import encode_png

    rng = np.random.default_rng(4)
    for shape, dtype in [((1, 1, 3), np.uint8), ((7, 5, 3), np.uint8), ((1, 9), np.uint8), ((9, 1), np.uint16),
                         ((33, 17), np.uint16), ((40, 23), np.uint8)]:
        img = rng.integers(0, np.iinfo(dtype).max + 1, size=shape, dtype=dtype)
        for level in (0, 1, 9):
            back = cv2.imdecode(np.frombuffer(encode_png(img, level), np.uint8), cv2.IMREAD_UNCHANGED)
            if img.ndim == 3:
                back = cv2.cvtColor(back, cv2.COLOR_BGR2RGB)
            assert back.dtype == img.dtype and np.array_equal(back.reshape(img.shape), img), (shape, level)
    for bad in (np.zeros((4, 4, 4), np.uint8), np.zeros((4, 4), np.float32), np.zeros((4, 4, 3), np.uint16)):
        with pytest.raises(FrameError, match="PNG: expected"):
            encode_png(bad)
    with pytest.raises(FrameError, match="level"):
        encode_png(np.zeros((2, 2), np.uint8), 10)


def png_row_filters(png: bytes, shape, bytes_per_px: int = 1) -> list[int]:
    import struct
    import zlib

    pos, idat = 8, b""
    while pos < len(png):
        n, kind = struct.unpack(">I4s", png[pos:pos + 8])
        if kind == b"IDAT":
            idat += png[pos + 8:pos + 8 + n]
        pos += 12 + n
    raw = zlib.decompress(idat)
    stride = 1 + shape[1] * bytes_per_px
    assert len(raw) == stride * shape[0]
    return [raw[r * stride] for r in range(shape[0])]


def test_depth_codec_units():
    d = np.array([[np.nan, 0.0, 1.2344, 1.2346, 70.0, -1.0]], np.float32)
    raw = depth_to_png16(d, 1000.0)
    assert raw.tolist() == [[0, 0, 1234, 1235, 0, 0]]  # invalid, negative and beyond 16 bits -> 0
    back = png16_to_depth(np.array([[0, 1500]], np.uint16), 1000.0)
    assert np.isnan(back[0, 0]) and back[0, 1] == np.float32(1.5)


def test_new_refuses_existing_recording(tmp_path, frame_factory):
    write_rec(tmp_path / "r", [frame_factory(0)])
    with pytest.raises(RecordingError, match="already holds a recording"):
        RecordingWriter(tmp_path / "r", frame_factory(0).intrinsics)


def test_append_after_torn_line(tmp_path, frame_factory):
    write_rec(tmp_path / "r", [frame_factory(0), frame_factory(1)])
    with open(tmp_path / "r" / "frames.jsonl", "ab") as f:
        f.write(b'{"seq": 2, "t_capt')  # a crash mid-line
    r = RecordingReader(tmp_path / "r")
    assert len(r) == 2 and r.torn_tail
    with RecordingWriter(tmp_path / "r", frame_factory(0).intrinsics, mode="append") as w:
        w.write(frame_factory(2))
    r = RecordingReader(tmp_path / "r")
    assert [e["seq"] for e in r.entries] == [0, 1, 2] and not r.torn_tail


WRITER_SCRIPT = r"""
import sys, time
sys.path.insert(0, sys.argv[2])
from conftest import make_frame
from edge.frame import Intrinsics
from edge.recording import RecordingWriter
intr = Intrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)
with RecordingWriter(sys.argv[1], intr) as w:
    i = 0
    while True:
        w.write(make_frame(intr, i))
        i += 1
        if i == 3:
            print("ready", flush=True)
"""


@pytest.mark.slow
def test_sigkill_mid_run_leaves_a_readable_recording(tmp_path):
    rec = tmp_path / "r"
    p = subprocess.Popen([PY, "-c", WRITER_SCRIPT, str(rec), str(ROOT / "tests")], stdout=subprocess.PIPE,
                         cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert p.stdout.readline().strip() == b"ready"
    time.sleep(0.4)
    p.send_signal(signal.SIGKILL)
    p.wait(10)
    r = RecordingReader(rec)
    n = len(r)
    assert n >= 3
    frames = list(r)  # every indexed frame loads completely
    assert [f.frame.seq for f in frames] == list(range(n)) and not r.bad
    # at most the frame in flight is missing: no indexed frame lacks files, no stray final files
    rgb_files = sorted(x for x in os.listdir(rec / "rgb") if not x.startswith("."))
    assert len(rgb_files) in (n, n + 1)


def corrupt(path, how):
    if how == "truncate":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif how == "delete":
        path.unlink()
    elif how == "dtype":
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(path), (img // 256).astype(np.uint8))


@pytest.mark.parametrize(
    "how, sub, msg",
    [
        ("truncate", "rgb", r"rgb/000002.png: truncated PNG"),
        ("delete", "depth", r"depth/000002.png: missing file"),
        ("dtype", "depth", r"depth/000002.png: expected a 16-bit single-channel depth PNG, got uint8"),
    ],
)
def test_bad_frame_is_named_or_skipped(tmp_path, frame_factory, how, sub, msg):
    write_rec(tmp_path / "r", [frame_factory(i) for i in range(5)])
    corrupt(tmp_path / "r" / sub / "000002.png", how)
    with pytest.raises(RecordingError, match=msg):
        list(RecordingReader(tmp_path / "r"))
    r = RecordingReader(tmp_path / "r", skip_bad=True)
    assert [x.frame.seq for x in r] == [0, 1, 3, 4]
    assert len(r.bad) == 1 and "000002.png" in r.bad[0].reason


def test_index_line_not_json(tmp_path, frame_factory):
    write_rec(tmp_path / "r", [frame_factory(i) for i in range(3)])
    idx = tmp_path / "r" / "frames.jsonl"
    lines = idx.read_text().splitlines()
    lines[1] = "this is not json"
    idx.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match=r"frames.jsonl:2: bad index line"):
        RecordingReader(tmp_path / "r")
    r = RecordingReader(tmp_path / "r", skip_bad=True)
    assert [x.frame.seq for x in r] == [0, 2] and len(r.bad) == 1


def test_wrong_size_frame_named(tmp_path, frame_factory):
    write_rec(tmp_path / "r", [frame_factory(i) for i in range(2)])
    cv2.imwrite(str(tmp_path / "r" / "rgb" / "000001.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(RecordingError, match=r"frames.jsonl:2 \(seq 1\): rgb: expected 48x64"):
        list(RecordingReader(tmp_path / "r"))


def test_missing_meta_is_clear(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(RecordingError, match="meta.json: missing file"):
        RecordingReader(tmp_path / "x")
    with pytest.raises(RecordingError, match="neither an arborseg recording"):
        open_recording(tmp_path / "x")


def test_tum_sequence(tmp_path):
    seq = tmp_path / "tum"
    (seq / "rgb").mkdir(parents=True)
    (seq / "depth").mkdir()
    rng = np.random.default_rng(1)
    rgb_lines, depth_lines, truth = ["# color images"], ["# depth maps"], []
    for i in range(4):
        t = 1305031102.175304 + i / 30
        rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        raw = rng.integers(2500, 40000, (48, 64)).astype(np.uint16)
        raw[0, :5] = 0
        cv2.imwrite(str(seq / f"rgb/{t:.6f}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(seq / f"depth/{t + 0.004:.6f}.png"), raw)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
        truth.append((rgb, raw))
    (seq / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (seq / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (seq / "groundtruth.txt").write_text(f"# t tx ty tz qx qy qz qw\n{1305031102.175304:.6f} 1 2 3 0 0 0 1\n")
    r = open_recording(seq)
    assert isinstance(r, TumReader) and len(r) == 4
    frames = list(r)
    for (rgb, raw), rec in zip(truth, frames):
        f = rec.frame
        assert np.array_equal(f.rgb, rgb)
        assert np.isnan(f.depth[0, 0]) and f.depth[10, 10] == np.float32(raw[10, 10]) / np.float32(5000)
    assert frames[0].frame.pose[:3, 3].tolist() == [1, 2, 3] and frames[1].frame.pose is None
    assert (frames[0].frame.intrinsics.fx, frames[0].frame.intrinsics.width) == (525.0, 64)


def test_tum_bad_list_line(tmp_path):
    (tmp_path / "rgb.txt").write_text("1.0\n")
    (tmp_path / "depth.txt").write_text("1.0 d.png\n")
    with pytest.raises(RecordingError, match=r"rgb.txt:1: expected 'timestamp filename'"):
        TumReader(tmp_path)


def test_append_after_restart_does_not_overwrite(tmp_path, frame_factory):
    """A service restarted mid-flight continues its recording; its source counts seq from 0 again."""
    write_rec(tmp_path / "r", [frame_factory(0), frame_factory(1)])
    with RecordingWriter(tmp_path / "r", frame_factory(0).intrinsics, mode="append") as w:
        w.write(frame_factory(0, seed=99))
    r = RecordingReader(tmp_path / "r")
    assert [e["seq"] for e in r.entries] == [0, 1, 0] and [e["rgb"] for e in r.entries][-1] == "rgb/000002.png"
    frames = list(r)
    assert np.array_equal(frames[0].frame.rgb, frame_factory(0).rgb)
    assert np.array_equal(frames[2].frame.rgb, frame_factory(0, seed=99).rgb)
