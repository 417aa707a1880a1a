"""Source 'rosbag': ROS 2 bags written here with rosbags' writer, read back as frames and replayed
through the graph."""
import json
import sys

import numpy as np
import pytest

from tests.conftest import arborseg

pytest.importorskip("rosbags", reason="needs the rosbag extra")

from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from edge.recording import RecordingError, RecordingReader  # noqa: E402
from edge.recording.rosbag import PRESETS, RosbagReader, TopicSet  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
Image = TS.types["sensor_msgs/msg/Image"]
CameraInfo = TS.types["sensor_msgs/msg/CameraInfo"]
Header = TS.types["std_msgs/msg/Header"]
Time = TS.types["builtin_interfaces/msg/Time"]
RegionOfInterest = TS.types["sensor_msgs/msg/RegionOfInterest"]

W, H = 32, 24
T0 = 1_700_000_000_000_000_000
PERIOD = 33_000_000  # ns


def header(t):
    return Header(stamp=Time(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000), frame_id="cam")


def image(t, w, h, encoding, pixels: np.ndarray, step=None):
    data = np.ascontiguousarray(pixels).view(np.uint8).reshape(-1)
    row = data.size // h
    return Image(header=header(t), height=h, width=w, encoding=encoding, is_bigendian=0,
                 step=row if step is None else step, data=data)


def info(t, w, h, fx=40.0, fy=41.0, cx=15.5, cy=11.5):
    return CameraInfo(header=header(t), height=h, width=w, distortion_model="plumb_bob", d=np.zeros(5),
                      k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0]), r=np.eye(3).reshape(-1),
                      p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1.0, 0]), binning_x=0, binning_y=0,
                      roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def colour(i, w=W, h=H):
    return np.random.default_rng(i).integers(0, 256, (h, w, 3), dtype=np.uint8)


def millimetres(i):
    mm = np.random.default_rng(100 + i).integers(300, 9000, (H, W)).astype(np.uint16)
    mm[0, :4] = 0  # invalid pixels
    return mm


def write_bag(path, topics: TopicSet, n=5, *, storage=StoragePlugin.MCAP, depth="16UC1", rgb_scale=1,
              extras=True):
    """n colour+depth pairs (depth stamped 4 ms after colour, colour as bgr8), one CameraInfo per
    frame; with extras: a colour image without depth, an undecodable depth message and a colour
    image whose data is too short (both counted skips)."""
    with Writer(path, version=9, storage_plugin=storage) as w:
        rc = w.add_connection(topics.rgb, Image.__msgtype__, typestore=TS)
        dc = w.add_connection(topics.depth, Image.__msgtype__, typestore=TS)
        ic = w.add_connection(topics.info, CameraInfo.__msgtype__, typestore=TS)

        def put(conn, t, msg):
            w.write(conn, t, TS.serialize_cdr(msg, msg.__msgtype__))

        for i in range(n):
            t = T0 + i * PERIOD
            bgr = colour(i, W * rgb_scale, H * rgb_scale)[:, :, ::-1]
            put(ic, t, info(t, W * rgb_scale, H * rgb_scale))
            put(rc, t, image(t, W * rgb_scale, H * rgb_scale, "bgr8", bgr))
            if depth == "16UC1":
                put(dc, t + 4_000_000, image(t + 4_000_000, W, H, "16UC1", millimetres(i)))
            else:
                m = millimetres(i).astype(np.float32) / 1000
                m[millimetres(i) == 0] = np.nan
                put(dc, t + 4_000_000, image(t + 4_000_000, W, H, "32FC1", m))
        if extras:
            t = T0 + n * PERIOD
            put(rc, t, image(t, W, H, "rgb8", colour(n)))  # no depth within 20 ms
            t = T0 + (n + 1) * PERIOD
            put(rc, t, image(t, W, H, "rgb8", colour(n + 1)))
            w.write(dc, t + 1_000_000, b"\x00\x01\x00\x00garbage")  # undecodable
            t = T0 + (n + 2) * PERIOD
            put(rc, t, image(t, W, H, "rgb8", colour(n + 2)[:10], step=W * 3))  # too few rows of data
            put(dc, t, image(t, W, H, "16UC1", millimetres(n + 2)))
    return path


def expected_depth(i):
    mm = millimetres(i)
    d = mm.astype(np.float32) / np.float32(1000)
    d[mm == 0] = np.nan
    return d


def test_realsense_bag_frames_values_and_skips(tmp_path):
    topics = PRESETS["realsense"]
    bag = write_bag(tmp_path / "rs", topics, n=5)
    r = RosbagReader(bag, topics)
    # 5 good pairs + the pair whose colour data is short; unpaired: the colour image without depth
    # and the one whose depth message is undecodable
    assert len(r) == 6 and r.unpaired == 2
    assert [(b.where, "undecodable" in b.reason) for b in r.bad] == [(f"{topics.depth}[5]", True)]
    frames = list(r)
    assert len(frames) == 5
    assert r.bad[1].where == f"{topics.rgb}[7] + {topics.depth}[6]" and "bytes of data" in r.bad[1].reason
    for i, f in enumerate(frames):
        assert f.t_wall_ns == T0 + i * PERIOD
        assert np.array_equal(f.rgb, colour(i))  # bgr8 swapped to RGB
        assert np.array_equal(f.depth, expected_depth(i), equal_nan=True)
        assert (f.intrinsics.fx, f.intrinsics.fy, f.intrinsics.cx, f.intrinsics.cy) == (40.0, 41.0, 15.5, 11.5)
        assert f.intrinsics.size == (W, H) and f.source_id == "rosbag:rs"


def test_zed_style_single_file_metres_and_resized_colour(tmp_path):
    topics = TopicSet("/cam/left/image", "/cam/depth/registered", "/cam/left/info")
    write_bag(tmp_path / "z", topics, n=3, storage=StoragePlugin.SQLITE3, depth="32FC1", rgb_scale=2, extras=False)
    db3 = next((tmp_path / "z").glob("*.db3"))
    r = RosbagReader(db3, topics)
    frames = list(r)
    assert len(frames) == 3 and r.bad == [] and r.unpaired == 0
    for i, f in enumerate(frames):
        assert np.array_equal(f.depth, expected_depth(i), equal_nan=True)
        assert f.rgb.shape == (H, W, 3)
        # the 2x colour image is area-averaged onto the depth grid
        big = colour(i, 2 * W, 2 * H).astype(np.float32)
        mean = big.reshape(H, 2, W, 2, 3).mean(axis=(1, 3))
        assert np.abs(f.rgb.astype(np.float32) - mean).max() <= 1.0
    # CameraInfo of the 64x48 colour camera scaled onto the 32x24 grid
    intr = frames[0].intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (20.0, 20.5, 7.5, 5.5)


def test_missing_topic_names_it_and_lists_the_bag(tmp_path):
    bag = write_bag(tmp_path / "oak", PRESETS["oak"], n=2, extras=False)
    with pytest.raises(RecordingError) as err:
        RosbagReader(bag, PRESETS["zed"])
    msg = str(err.value)
    assert "/zed/zed_node/rgb/image_rect_color" in msg and "rgb_topic" in msg and "/oak/rgb/image_raw" in msg
    with pytest.raises(RecordingError, match="no such bag"):
        RosbagReader(tmp_path / "nope", PRESETS["oak"])
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not a readable bag"):
        RosbagReader(tmp_path / "junk.mcap", PRESETS["oak"])


def test_source_loops_and_counts(tmp_path):
    from edge.stage import StageContext
    from edge.stages.rosbag import RosbagConfig, RosbagSource

    bag = write_bag(tmp_path / "b", PRESETS["oak"], n=2)
    counts = {}
    src = RosbagSource(RosbagConfig(path=str(bag), preset="oak", loop=True))
    src.open(StageContext("rosbag", count=lambda k, n=1: counts.__setitem__(k, counts.get(k, 0) + n)))
    seqs = [src.read().seq for _ in range(5)]
    src.close()
    assert seqs == [0, 1, 2, 3, 4]
    # counted: the undecodable message at open, the short colour image once per pass (3 passes begun)
    assert counts["unpaired_frames"] == 2 and counts["bad_frames"] == 3


def test_realtime_paces_by_header_stamps(tmp_path):
    import time

    from edge.stage import StageContext
    from edge.stages.rosbag import RosbagConfig, RosbagSource

    bag = write_bag(tmp_path / "b", PRESETS["oak"], n=4, extras=False)
    src = RosbagSource(RosbagConfig(path=str(bag), preset="oak", rate="realtime", speed=0.5))
    src.open(StageContext("rosbag"))
    t0 = time.monotonic()
    stamps = [src.read().t_wall_ns for _ in range(4)]
    elapsed = time.monotonic() - t0
    src.close()
    assert src.live and stamps == [T0 + i * PERIOD for i in range(4)]
    assert 3 * PERIOD / 1e9 / 0.5 * 0.9 <= elapsed < 1.0  # 3 periods at half speed: about 0.2 s


def test_missing_extra_names_it(tmp_path, monkeypatch):
    from edge.optional import ExtraMissing

    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    (tmp_path / "b").mkdir()
    with pytest.raises(ExtraMissing, match=r"pip install -e '\.\[rosbag\]'"):
        RosbagReader(tmp_path / "b", PRESETS["oak"])


@pytest.mark.slow
def test_record_a_bag_through_the_graph(tmp_path):
    """`arborseg record --source rosbag`: the bag's frames through the graph into a recording."""
    bag = write_bag(tmp_path / "field", PRESETS["oak"], n=4)
    out = tmp_path / "rec"
    # a config of its own: only the stages this graph uses, hardware-free
    cfg = tmp_path / "bag.toml"
    cfg.write_text(f'[graph]\nsource = "rosbag"\nsinks = ["null"]\n\n[rosbag]\npath = "{bag}"\npreset = "oak"\n')
    p = arborseg("record", "--config", cfg, "--source", "rosbag", "--out", out, "--json")
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    assert summary["stages"]["rosbag"]["frames"] == 4
    assert "bad_frames" in json.dumps(summary) and "unpaired_frames" in json.dumps(summary)
    rec = RecordingReader(out)
    assert len(rec) == 4
    for i in range(4):
        f = rec.load(i).frame
        assert np.array_equal(f.rgb, colour(i))
        assert np.array_equal(f.depth, expected_depth(i), equal_nan=True)
        assert f.t_wall_ns == T0 + i * PERIOD
    bad = arborseg("run", "--config", cfg, "--set", "rosbag.preset=zed")
    assert bad.returncode != 0 and "/zed/zed_node/rgb/image_rect_color" in bad.stderr
    assert "Traceback" not in bad.stderr
