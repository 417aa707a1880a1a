"""`arborseg export-mcap`: a recording written as MCAP with Foxglove schemas, read back with the
`mcap` library and decoded with the protobuf schemas the file itself carries."""
import json

import numpy as np
import pytest

from tests.conftest import arborseg, make_frame

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

pytest.importorskip("foxglove", reason="needs the foxglove extra")
mcap_reader = pytest.importorskip("mcap.reader", reason="needs the foxglove extra")
pytest.importorskip("google.protobuf", reason="needs protobuf (foxglove extra)")

from edge.foxglove.channels import ChannelSettings  # noqa: E402
from edge.foxglove.export import export_mcap  # noqa: E402
from edge.recording import RecordingError, RecordingReader, RecordingWriter  # noqa: E402
from edge.recording.codec import read_png  # noqa: E402

N = 4


@pytest.fixture
def recording(tmp_path, small_intrinsics):
    """A recording of N frames with ground truth and predictions; wall times 2 s apart."""
    path = tmp_path / "rec"
    with RecordingWriter(path, small_intrinsics, source_id="cam-test") as w:
        for i in range(N):
            f = make_frame(small_intrinsics, seq=i)
            f.t_wall_ns = 1_700_000_000_000_000_000 + i * 2_000_000_000 + 123
            pred = np.full(small_intrinsics.shape, i % 6, np.uint8)
            pred[0, 0] = 255  # a void pixel
            w.write(f, pred=pred)
    return path


def _decoder():
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    classes = {}

    def decode(schema, data):
        cls = classes.get(schema.id)
        if cls is None:
            assert schema.encoding == "protobuf"
            pool = descriptor_pool.DescriptorPool()
            for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                pool.Add(fd)
            cls = classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        return cls.FromString(data)

    return decode


def read_mcap(path):
    """(summary, metadata, {topic: [(log_time, schema name, decoded message)]})"""
    decode = _decoder()
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        r = mcap_reader.make_reader(fh)
        summary = r.get_summary()
        for schema, channel, m in r.iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((m.log_time, schema.name, decode(schema, m.data)))
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    return summary, meta, out


def test_export_raw_matches_recording(recording, tmp_path):
    out = tmp_path / "rec.mcap"
    s = export_mcap(recording, out)
    assert (s.frames, s.bad) == (N, [])
    summary, meta, msgs = read_mcap(out)
    p = "/arborseg"
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert topics == {f"{p}/rgb": "foxglove.RawImage", f"{p}/depth": "foxglove.RawImage",
                      f"{p}/calibration": "foxglove.CameraCalibration",
                      f"{p}/labels": "foxglove.RawImage", f"{p}/labels/color": "foxglove.RawImage",
                      f"{p}/gt_labels": "foxglove.RawImage", f"{p}/gt_labels/color": "foxglove.RawImage"}
    assert all(c.message_encoding == "protobuf" for c in summary.channels.values())
    assert sorted(summary.statistics.channel_message_counts.values()) == [N] * 7
    assert s.messages == 7 * N and summary.statistics.message_count == 7 * N
    lab_meta = next(c.metadata for c in summary.channels.values() if c.topic == f"{p}/labels")
    assert json.loads(lab_meta["classes"]) == ["ground", "sky", "trunk", "branch", "twig", "leaf"]

    reader = RecordingReader(recording)
    assert json.loads(meta["arborseg"]["intrinsics"])["fx"] == reader.intrinsics.fx
    assert meta["arborseg"]["source_id"] == "cam-test" and meta["arborseg"]["frames"] == str(N)
    intr = reader.intrinsics
    for i, entry in enumerate(reader.entries):
        rec = reader.load(i)
        t = entry["t_wall_ns"]
        for topic in topics:
            log_time, _, m = msgs[topic][i]
            assert log_time == t, topic
            assert (m.timestamp.seconds, m.timestamp.nanos) == divmod(t, 1_000_000_000), topic
            assert m.frame_id == "camera"
        _, _, rgb = msgs[f"{p}/rgb"][i]
        assert (rgb.width, rgb.height, rgb.encoding, rgb.step) == (intr.width, intr.height, "rgb8", 3 * intr.width)
        assert rgb.data == rec.frame.rgb.tobytes()
        _, _, dep = msgs[f"{p}/depth"][i]
        assert (dep.encoding, dep.step) == ("16UC1", 2 * intr.width)
        # millimetre depth: the very values of the recording's 16-bit PNG
        raw = read_png(recording / entry["depth"], "depth16")
        assert dep.data == raw.astype("<u2").tobytes()
        _, _, gt = msgs[f"{p}/gt_labels"][i]
        assert gt.encoding == "mono8" and gt.data == read_png(recording / entry["labels"], "label8").tobytes()
        _, _, pred = msgs[f"{p}/labels"][i]
        assert pred.data == rec.pred.tobytes()
        _, _, col = msgs[f"{p}/labels/color"][i]
        colour = np.frombuffer(col.data, np.uint8).reshape(intr.height, intr.width, 3)
        assert tuple(colour[1, 1]) == reader.classes.palette[i % 6] and tuple(colour[0, 0]) == (0, 0, 0)
        _, _, cal = msgs[f"{p}/calibration"][i]
        assert (cal.width, cal.height, cal.distortion_model) == (intr.width, intr.height, "plumb_bob")
        assert list(cal.K) == [intr.fx, 0, intr.cx, 0, intr.fy, intr.cy, 0, 0, 1]
        assert list(cal.P)[:3] == [intr.fx, 0, intr.cx]


def test_export_png_and_metres(recording, tmp_path):
    import cv2

    out = tmp_path / "c.mcap"
    export_mcap(recording, out, ChannelSettings(prefix="/tree", image_format="png", depth_encoding="32FC1",
                                                frame_id="oak"))
    summary, _, msgs = read_mcap(out)
    assert {c.topic for c in summary.channels.values()} >= {"/tree/rgb", "/tree/depth", "/tree/labels/color"}
    reader = RecordingReader(recording)
    for i in range(N):
        f = reader.load(i).frame
        _, schema, rgb = msgs["/tree/rgb"][i]
        assert schema == "foxglove.CompressedImage" and rgb.format == "png" and rgb.frame_id == "oak"
        decoded = cv2.cvtColor(cv2.imdecode(np.frombuffer(rgb.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.array_equal(decoded, f.rgb)
        _, _, dep = msgs["/tree/depth"][i]
        assert dep.encoding == "32FC1"
        metres = np.frombuffer(dep.data, "<f4").reshape(f.depth.shape)
        assert np.array_equal(metres, f.depth, equal_nan=True)


def test_bad_frame_stops_or_is_skipped(recording, tmp_path):
    png = recording / "rgb" / "000002.png"
    png.write_bytes(png.read_bytes()[:200])
    out = tmp_path / "x.mcap"
    with pytest.raises(RecordingError, match="000002.png"):
        export_mcap(recording, out)
    assert not out.exists() and list(tmp_path.glob(".x.mcap*")) == []
    s = export_mcap(recording, out, skip_bad=True)
    assert s.frames == N - 1 and len(s.bad) == 1 and "000002.png" in s.bad[0]
    summary, _, _ = read_mcap(out)
    assert sorted(set(summary.statistics.channel_message_counts.values())) == [N - 1]


@pytest.mark.slow
def test_cli_export_and_errors(recording, tmp_path):
    out = tmp_path / "cli.mcap"
    p = arborseg("export-mcap", recording, "--out", out, "--images", "jpeg")
    assert p.returncode == 0, p.stderr
    assert f"{N} frames" in p.stdout and "/arborseg/rgb" in p.stdout
    summary, _, msgs = read_mcap(out)
    assert msgs["/arborseg/rgb"][0][2].format == "jpeg" and len(msgs["/arborseg/rgb"]) == N
    again = arborseg("export-mcap", recording, "--out", out)
    assert again.returncode == 2 and "exists already" in again.stderr and "Traceback" not in again.stderr
    missing = arborseg("export-mcap", tmp_path / "nope", "--out", tmp_path / "n.mcap")
    assert missing.returncode == 2 and "nope" in missing.stderr and missing.stderr.count("\n") == 1
    bad = arborseg("export-mcap", recording, "--out", tmp_path / "p.mcap", "--prefix", "tree")
    assert bad.returncode == 2 and "prefix" in bad.stderr


def test_missing_extra_is_one_line(recording, tmp_path, monkeypatch, capsys):
    import sys

    from edge.cli.main import main

    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove now fails as if not installed
    assert main(["export-mcap", str(recording), "--out", str(tmp_path / "m.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install -e '.[foxglove]'" in err and "foxglove-sdk" in err
    assert not (tmp_path / "m.mcap").exists()
