"""Sink 'foxglove': a real foxglove-sdk WebSocket server on loopback, checked by a `websockets`
client speaking the Foxglove WebSocket protocol (advertised channels, subscriptions, binary
message data decoded with the protobuf schemas the server advertises)."""
import base64
import json
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.conftest import ROOT, make_frame

pytest.importorskip("foxglove", reason="needs the foxglove extra")
ws_client = pytest.importorskip("websockets.sync.client", reason="needs the foxglove extra")
pytest.importorskip("google.protobuf", reason="needs protobuf (foxglove extra)")

from edge.recording.codec import depth_to_png16  # noqa: E402
from edge.stage import StageContext  # noqa: E402
from edge.stages.foxglove_sink import FoxgloveConfig, FoxgloveSink  # noqa: E402

#: the SDK's protocol name first, the name of the protocol's first version second
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MAIN = ["/arborseg/rgb", "/arborseg/depth", "/arborseg/calibration", "/arborseg/labels", "/arborseg/labels/color"]


class Viewer:
    """A minimal Foxglove WebSocket client."""

    def __init__(self, port: int, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.ws = ws_client.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=2)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        self.channels: dict[str, dict] = {}
        self.server_info = None
        self.subs: dict[int, str] = {}
        self._decoders: dict[str, object] = {}
        self.data: list[tuple[str, int, bytes]] = []

    def _handle(self, m) -> None:
        if isinstance(m, str):
            op = json.loads(m)
            if op["op"] == "serverInfo":
                self.server_info = op
            elif op["op"] == "advertise":
                for ch in op["channels"]:
                    self.channels[ch["topic"]] = ch
        elif m[0] == 0x01:  # message data: opcode, subscription id u32, log time u64, payload
            sub, log_time = struct.unpack_from("<IQ", m, 1)
            self.data.append((self.subs[sub], log_time, bytes(m[13:])))

    def pump(self, until, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while not until():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                self._handle(self.ws.recv(timeout=left))
            except TimeoutError:
                return until()
        return True

    def subscribe(self, topics) -> None:
        subs = []
        for topic in topics:
            sid = len(self.subs) + 1
            self.subs[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def decode(self, topic: str, payload: bytes):
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        cls = self._decoders.get(topic)
        if cls is None:
            ch = self.channels[topic]
            assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf"
            pool = descriptor_pool.DescriptorPool()
            for fd in descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"])).file:
                pool.Add(fd)
            cls = self._decoders[topic] = message_factory.GetMessageClass(pool.FindMessageTypeByName(ch["schemaName"]))
        return cls.FromString(payload)

    def __enter__(self) -> "Viewer":
        self.ws.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.ws.__exit__(*exc)


def _wait(cond, timeout=5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


@pytest.fixture
def counts():
    return {}


def _open(counts, **kw):
    sink = FoxgloveSink(FoxgloveConfig(port=0, **kw))
    sink.open(StageContext("foxglove", count=lambda k, n=1: counts.__setitem__(k, counts.get(k, 0) + n)))
    return sink


def _labelled(intr, seq, t_wall):
    f = make_frame(intr, seq=seq)
    f.t_wall_ns = t_wall
    f.t_capture_ns = seq * 10_000_000  # 10 ms apart
    return f.derive(labels=np.full(intr.shape, seq % 6, np.uint8))


def test_channels_advertised_and_subscribed_messages_arrive(small_intrinsics, counts):
    sink = _open(counts, image_format="raw")
    try:
        with Viewer(sink.port) as viewer:
            assert viewer.pump(lambda: all(t in viewer.channels for t in MAIN))
            assert viewer.ws.subprotocol in SUBPROTOCOLS and viewer.server_info["name"] == "arborseg"
            assert {t: viewer.channels[t]["schemaName"] for t in MAIN} == {
                "/arborseg/rgb": "foxglove.RawImage", "/arborseg/depth": "foxglove.RawImage",
                "/arborseg/calibration": "foxglove.CameraCalibration", "/arborseg/labels": "foxglove.RawImage",
                "/arborseg/labels/color": "foxglove.RawImage"}
            # no subscriber yet: the frame is not encoded at all
            sink.consume(_labelled(small_intrinsics, 1, 5))
            assert sink.channels.messages == 0
            wanted = ["/arborseg/rgb", "/arborseg/depth", "/arborseg/calibration", "/arborseg/labels"]
            viewer.subscribe(wanted)
            assert _wait(lambda: all(sink.channels.subscribed(s) for s in ("rgb", "depth", "calibration", "labels")))
            assert not sink.channels.subscribed("labels_color")
            t = 1_700_000_000_123_456_789
            frame = _labelled(small_intrinsics, 3, t)
            sink.consume(frame)
            assert viewer.pump(lambda: len(viewer.data) >= 4)
            assert sink.channels.messages == 4  # the subscribed streams only were encoded
            # the ground-truth channels are advertised with the first frame that carries ground truth
            assert viewer.pump(lambda: "/arborseg/gt_labels" in viewer.channels)
            # nothing arrives on the streams nobody subscribed to
            assert not viewer.pump(lambda: len(viewer.data) > 4, timeout=0.3)
            got = {topic: (log_time, viewer.decode(topic, payload)) for topic, log_time, payload in viewer.data}
            assert sorted(got) == sorted(wanted)
            assert all(log_time == t for log_time, _ in got.values())
            rgb = got["/arborseg/rgb"][1]
            assert (rgb.width, rgb.height, rgb.encoding) == (64, 48, "rgb8") and rgb.data == frame.rgb.tobytes()
            assert (rgb.timestamp.seconds, rgb.timestamp.nanos) == divmod(t, 1_000_000_000)
            dep = got["/arborseg/depth"][1]
            assert dep.encoding == "16UC1" and dep.data == depth_to_png16(frame.depth, 1000).astype("<u2").tobytes()
            assert got["/arborseg/labels"][1].data == frame.labels.tobytes()
            cal = got["/arborseg/calibration"][1]
            assert list(cal.K) == [100.0, 0, 31.5, 0, 100.0, 23.5, 0, 0, 1] and cal.frame_id == "camera"
    finally:
        sink.close()


def test_jpeg_and_rate_limit(small_intrinsics, counts):
    import cv2

    sink = _open(counts, max_rate_hz=20)  # one frame in 50 ms; frames come every 10 ms
    try:
        with Viewer(sink.port) as viewer:
            assert viewer.pump(lambda: "/arborseg/rgb" in viewer.channels)
            assert viewer.channels["/arborseg/rgb"]["schemaName"] == "foxglove.CompressedImage"
            viewer.subscribe(["/arborseg/rgb"])
            assert _wait(lambda: sink.channels.subscribed("rgb"))
            frames = [_labelled(small_intrinsics, i, 1_000 + i) for i in range(10)]
            for f in frames:
                sink.consume(f)
            assert viewer.pump(lambda: len(viewer.data) >= 2)
            assert not viewer.pump(lambda: len(viewer.data) > 2, timeout=0.3)
            assert [log_time for _, log_time, _ in viewer.data] == [1_000, 1_005]
            assert counts["rate_limited"] == 8
            msg = viewer.decode("/arborseg/rgb", viewer.data[0][2])
            assert msg.format == "jpeg"
            img = cv2.cvtColor(cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            assert img.shape == frames[0].rgb.shape
    finally:
        sink.close()


def test_port_in_use_is_one_line_error(counts):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        sink = FoxgloveSink(FoxgloveConfig(port=port))
        with pytest.raises(ValueError, match=rf"127\.0\.0\.1:{port}.*foxglove\.port"):
            sink.open(StageContext("foxglove"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_live_graph_serves_a_viewer(tmp_path):
    """`arborseg run`: the bundled recording, paced, into the foxglove sink; a viewer receives frames."""
    port = _free_port()
    cfg = tmp_path / "fox.toml"
    cfg.write_text(f'[graph]\nsource = "recorded"\nsinks = ["foxglove"]\n\n'
                   f'[recorded]\npath = "{ROOT / "data" / "demo"}"\nrate = "realtime"\nloop = true\n\n'
                   f'[foxglove]\nport = {port}\n')
    proc = subprocess.Popen([sys.executable, "-m", "edge.cli.main", "run", "--config", str(cfg), "--duration", "4",
                             "--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with Viewer(port, timeout=15) as viewer:
            assert viewer.pump(lambda: "/arborseg/gt_labels/color" in viewer.channels, timeout=10)
            viewer.subscribe(["/arborseg/rgb", "/arborseg/gt_labels/color"])
            assert viewer.pump(lambda: len({t for t, _, _ in viewer.data}) == 2, timeout=10)
            times = [log_time for topic, log_time, _ in viewer.data if topic == "/arborseg/rgb"]
            assert times == sorted(times)
            colour = viewer.decode("/arborseg/gt_labels/color", next(p for t, _, p in viewer.data if t.endswith("color")))
            assert colour.format == "png"
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, err
    assert json.loads(out)["stages"]["foxglove"]["frames"] > 0
