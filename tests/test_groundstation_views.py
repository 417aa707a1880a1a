"""What the ground station computes for its page, without sessions or a browser: the samples are
encoded by the real publisher sink and decoded by the real station (GroundStation.handle)."""
from __future__ import annotations

import json
import math
import time

import cv2
import numpy as np
import pytest

from zenoh_util import scene_frames

from edge.classes import SIX
from edge.groundstation.station import GroundStation, Received
from edge.zenoh import schema
from edge.zenoh.publisher import ZenohConfig, ZenohPublisherSink
from edge.zenoh.session import SessionSettings

STREAMS = (schema.LABELS, schema.MASKED_DEPTH, schema.OVERLAY, schema.COLOR, schema.DEPTH)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def station(robot="*", camera="*", **kw) -> GroundStation:
    return GroundStation(SessionSettings(connect=["tcp/127.0.0.1:1"]), robot=robot, camera=camera, **kw)


def feed(st: GroundStation, frames, robot="robot1", camera="cam0", streams=STREAMS, info=True) -> None:
    """Publish ``frames`` through the sink's encoder into the station, as zenoh would deliver them."""
    sink = ZenohPublisherSink(ZenohConfig(robot=robot, camera=camera, labels_from="gt"))
    sink._intrinsics = frames[0].intrinsics.to_dict()
    for f in frames:
        for s in streams:
            payload, att = sink._encode(s, f, f.gt_labels, "ground-truth")
            st.handle(Received(schema.key(robot, camera, s), payload, att, time.time_ns()))
    if info:
        st.sources[f"{robot}/{camera}"].info = json.loads(sink._info())


def source_view(st: GroundStation, name: str) -> dict:
    return next(s for s in st.snapshot()["sources"] if s["name"] == name)


class _Ctx:
    def count(self, key, n=1):
        pass


def test_the_mavlink_picture_is_what_the_mavlink_sink_sends_for_that_frame():
    from edge.mavlink.leafgrid import frame_fractions
    from edge.stages.mavlink_sink import MavlinkConfig, MavlinkSink

    sink = MavlinkSink(MavlinkConfig())
    sink.ctx = _Ctx()
    frames = scene_frames(21)
    checked = 0
    for f in frames[::5]:
        st = station()
        feed(st, [f])
        view = source_view(st, "robot1/cam0")
        assert view["view"]["seq"] == f.seq and view["hint_note"] == "from depth and labels"
        hint = view["hint"]
        want = sink.obstacle_message(f).distances[:24]
        got = [s["cm"] for s in hint["sectors"]]
        # the station has depth in whole millimetres: a centimetre boundary may fall between
        assert max(abs(a - b) for a, b in zip(got, want)) <= 1
        assert [s["state"] for s in hint["sectors"]] == [
            "unknown" if v == 65535 else "clear" if v > 1000 else "obstacle" for v in want]
        for s, v in zip(hint["sectors"], got):
            assert (s["distance_m"] == v / 100) if s["state"] == "obstacle" else s["distance_m"] is None
        leaf, wood = frame_fractions(f.gt_labels, (2, 3, 4), (5,))
        assert hint["leaf_frac"] == pytest.approx(leaf) and hint["wood_frac"] == pytest.approx(wood)
        checked += sum(s["state"] == "obstacle" for s in hint["sectors"])
    assert checked > 0, "the scene shows wood in some sector"


def test_the_mavlink_picture_waits_for_intrinsics_and_falls_back_to_masked_depth():
    f = scene_frames(1)[0]
    st = station()
    feed(st, [f], info=False)
    st.sources["robot1/cam0"].info = {"intrinsics": {"fx": "x"}}  # malformed: no picture, no crash
    assert source_view(st, "robot1/cam0")["hint"] is None
    assert source_view(st, "robot1/cam0")["hint_note"] == "waiting for the edge's intrinsics (info)"
    st = station()
    feed(st, [f], streams=(schema.LABELS, schema.MASKED_DEPTH, schema.OVERLAY))
    view = source_view(st, "robot1/cam0")
    assert view["hint"] is not None and view["hint_note"].startswith("from masked depth")
    assert view["view"]["have"] == [schema.LABELS, schema.MASKED_DEPTH, schema.OVERLAY]


def test_label_view_is_the_palette_with_void_transparent_and_the_legend_matches():
    f = scene_frames(1)[0]
    labels = f.gt_labels.copy()
    labels[0, :5] = 255
    labels[1, 0] = 9  # an id the table does not have
    f = type(f)(**{**f.__dict__, "gt_labels": labels})
    st = station()
    feed(st, [f])
    view = source_view(st, "robot1/cam0")
    assert view["legend"] == {"names": list(SIX.names), "palette": [list(c) for c in SIX.palette]}
    seq, ctype, png = st.view_image("robot1/cam0", "labels", f.seq)
    assert (seq, ctype) == (f.seq, "image/png")
    rgba = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGBA)
    known = labels < 6
    assert np.array_equal(rgba[known][:, :3], np.asarray(SIX.palette, np.uint8)[labels[known]])
    assert (rgba[known][:, 3] == 255).all() and (rgba[~known][:, 3] == 0).all()
    # a palette from the edge's info is used when well formed, refused (table kept) when not
    src = st.sources["robot1/cam0"]
    names = ["a", "b", "c", "d", "e", "f"]
    src.info = {**src.info, "classes": {"names": names, "palette": [[i, 2 * i, 3 * i] for i in range(6)]}}
    assert source_view(st, "robot1/cam0")["legend"]["palette"][5] == [5, 10, 15]
    src.info = {**src.info, "classes": {"names": names, "palette": [[300, 0, 0]] * 6}}
    assert source_view(st, "robot1/cam0")["legend"]["palette"] == [list(c) for c in SIX.palette]


def test_depth_views_share_one_span_and_zero_is_black():
    f = scene_frames(21)[20]  # with leaves
    st = station()
    feed(st, [f])
    span = source_view(st, "robot1/cam0")["view"]["depth_span_mm"]
    depth_mm = (f.depth * 1000).round()
    valid = depth_mm[depth_mm > 0]
    assert span == [int(np.percentile(valid, 2)), int(np.percentile(valid, 98))]
    img = {}
    for kind in ("depth", "masked_depth"):
        _, ctype, png = st.view_image("robot1/cam0", kind, f.seq)
        img[kind] = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    leaf = f.gt_labels == 5
    both = (depth_mm > 0) & ~leaf
    assert np.array_equal(img["depth"][both], img["masked_depth"][both]), "one colour scale for both"
    assert leaf.any() and img["depth"][leaf & (depth_mm > 0)].any()
    assert not img["masked_depth"][leaf].any() and not img["depth"][depth_mm == 0].any()
    near, far = np.unravel_index(np.argmin(np.where(both, depth_mm, 1e9)), both.shape), \
        np.unravel_index(np.argmax(np.where(both, depth_mm, -1)), both.shape)
    assert img["depth"][near][2] > img["depth"][near][0], "near is red"  # BGR
    assert img["depth"][far][0] > img["depth"][far][2], "far is blue"


def test_sources_are_kept_apart_go_offline_and_hostile_samples_are_counted(monkeypatch):
    import edge.groundstation.station as station_mod

    clock = Clock()
    st = station(clock=clock)
    frames = scene_frames(3)
    feed(st, frames, robot="robot1")
    feed(st, frames[:1], robot="robot2", camera="front")
    snap = st.snapshot()
    assert [s["key"] for s in snap["sources"]] == ["arborseg/robot1/cam0/*", "arborseg/robot2/front/*"]
    assert [s["streams"]["labels"]["received"] for s in snap["sources"]] == [3, 1]
    assert [s["state"] for s in snap["sources"]] == ["online", "online"]
    clock.t += 1.0
    feed(st, frames[2:], robot="robot1")
    clock.t += 0.6
    assert [s["state"] for s in st.snapshot()["sources"]] == ["online", "offline"]
    # hostile samples: a key of the wrong shape, an image that is not the announced size, a
    # stats document with NaN; each counted, none stops the station or breaks the page's JSON
    good_payload, good_att = ZenohPublisherSink(ZenohConfig(labels_from="gt"))._encode(
        schema.COLOR, frames[0], frames[0].gt_labels, "m")
    bad_att = json.dumps({**json.loads(good_att), "width": 10}).encode()
    nan_stats = b'{"schema": 1, "fps": NaN, "drops": {"put_errors": Infinity}}'
    stats_att = json.dumps({**json.loads(good_att), "stream": "stats"}).encode()
    items = [Received("arborseg/robot1/labels", good_payload, good_att, 0),
             Received(schema.key("robot1", "cam0", schema.COLOR), good_payload, bad_att, 0),
             Received(schema.key("robot1", "cam0", schema.STATS), nan_stats, stats_att, 0)]
    for it in items:
        st._q.put(it)
    st._stop.clear()
    import threading

    t = threading.Thread(target=st._work, daemon=True)
    t.start()
    deadline = time.monotonic() + 5
    while not st._q.empty() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)
    st._stop.set()
    t.join(2)
    assert st.failed is None and st.bad_samples == 2
    assert st.sources["robot1/cam0"].streams[schema.COLOR].errors == 1
    from edge.groundstation.page import finite

    text = json.dumps(finite(st.snapshot()), allow_nan=False)
    assert '"fps": null' in text and '"put_errors": null' in text
    # a depth frame of another size than its labels (each matching its own header): no picture, a note
    small = scene_frames(1, 32, 24)[0]
    payload, att = ZenohPublisherSink(ZenohConfig(labels_from="gt"))._encode(
        schema.DEPTH, small, small.gt_labels, "m")
    att = json.dumps({**json.loads(att), "seq": 2}).encode()
    st.handle(Received(schema.key("robot1", "cam0", schema.DEPTH), payload, att, time.time_ns()))
    view = source_view(st, "robot1/cam0")
    assert view["view"]["seq"] == 2 and view["hint"] is None and view["hint_note"] == "labels and depth of frame 2 differ in size"
    assert st.view_image("robot1/cam0", "depth", 2)[1] == "image/png"
    # no more than MAX_SOURCES robot/camera pairs are kept
    monkeypatch.setattr(station_mod, "MAX_SOURCES", 2)
    feed(st, frames[:1], robot="robot3", info=False)
    assert len(st.sources) == 2 and st.refused_sources == len(STREAMS)


def test_a_publisher_restart_starts_the_frames_afresh():
    import dataclasses

    frames = scene_frames(22)
    st = station()
    feed(st, frames[:2])
    before = st.view_image("robot1/cam0", "labels", 1)[2], source_view(st, "robot1/cam0")["hint"]
    feed(st, frames[10:])
    # seq 0 and 1 again, of other pictures: the edge restarted
    feed(st, [dataclasses.replace(f, seq=k) for k, f in enumerate(frames[20:22])])
    src = st.sources["robot1/cam0"]
    assert list(src.frames[schema.LABELS]) == [0, 1] and src.view_seq() == 1
    assert source_view(st, "robot1/cam0")["streams"]["labels"]["seq_resets"] == 1
    # nothing drawn for the first seq 1 is shown for the second
    png = st.view_image("robot1/cam0", "labels", 1)[2]
    got = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGB)
    assert png != before[0] and np.array_equal(got, SIX.colorize(frames[21].gt_labels))
    assert source_view(st, "robot1/cam0")["hint"] != before[1]


class _Pub:
    class matching_status:  # noqa: N801 - zenoh's attribute name
        matching = True

    def __init__(self, sent, stream):
        self.sent, self.stream = sent, stream

    def put(self, payload, attachment):
        self.sent.append((self.stream, json.loads(attachment)["seq"], payload))


def test_previews_go_out_together_at_the_preview_rate_and_decode_to_the_frame():
    from edge.stage import StageContext
    from edge.zenoh.render import masked_depth_mm
    from edge.zenoh.stats import StatsWindow

    sink = ZenohPublisherSink(ZenohConfig(labels_from="gt", overlay_hz=1.0))
    sink.ctx = StageContext("zenoh")
    sink.stats = StatsWindow(1.0, model="", classes="tree6/v1")
    sent: list = []
    sink.publishers = {s: _Pub(sent, s) for s in schema.STREAMS}
    frames = scene_frames(24)[20:]  # frames with leaves
    for f in frames:
        sink.consume(f)
    by_stream = {s: [seq for st_, seq, _ in sent if st_ == s] for s in schema.STREAMS}
    assert by_stream[schema.LABELS] == [20, 21, 22, 23] and by_stream[schema.MASKED_DEPTH] == [20, 21, 22, 23]
    for s in schema.PREVIEWS:
        assert by_stream[s] == [20], f"{s}: one preview per 1/overlay_hz, of the same frame"
    payload = {s: p for s, seq, p in sent if seq == 20}
    depth = schema.decode_depth_mm(payload[schema.DEPTH], "depth", (48, 64))
    assert np.array_equal(depth, masked_depth_mm(frames[0].depth, frames[0].gt_labels, ()))
    assert depth[frames[0].gt_labels == 5].any(), "depth keeps the leaves that masked_depth removes"
    rgb = schema.decode_jpeg(payload[schema.COLOR], "color")
    assert rgb.shape == frames[0].rgb.shape
    assert math.isclose(float(np.abs(rgb.astype(int) - frames[0].rgb).mean()), 0, abs_tol=6)
    assert schema.ENCODINGS[schema.COLOR] == "image/jpeg;arborseg.color"
    assert schema.ENCODINGS[schema.DEPTH] == "image/png;arborseg.depth.u16.mm"


def _hostile_items():
    from hypothesis import strategies as st

    sink = ZenohPublisherSink(ZenohConfig(labels_from="gt"))
    # well-formed payloads of two frame sizes: a header may announce either
    good = [sink._encode(s, f, f.gt_labels, "m")[0] for f in (scene_frames(1)[0], scene_frames(1, 32, 24)[0])
            for s in STREAMS]
    header = st.fixed_dictionaries({
        "schema": st.sampled_from([1, 1, 2]), "seq": st.integers(-2, 3), "t_capture_ns": st.integers(0, 2**63),
        "width": st.sampled_from([0, 32, 64, 10**9]), "height": st.sampled_from([0, 24, 48]),
        "classes": st.sampled_from(["tree6/v1", "tree4/v1", "x"]), "model": st.just("m"),
        "stream": st.sampled_from(list(schema.STREAMS))})
    payload = st.one_of(st.sampled_from(good), st.binary(max_size=64),
                        st.sampled_from(good).map(lambda b: b[: len(b) // 2]))
    key = st.one_of(st.sampled_from([schema.key("robot1", "cam0", s) for s in STREAMS + (schema.STATS,)]),
                    st.sampled_from(["arborseg/robot1/cam0", "arborseg/a b/c/labels", "other/robot1/cam0/labels"]))
    return st.lists(st.tuples(key, payload, header.map(lambda h: json.dumps(h).encode())), min_size=1, max_size=6)


@pytest.mark.slow
def test_hostile_samples_never_break_the_page_state_or_the_pictures():
    from hypothesis import HealthCheck, given, settings

    from edge.groundstation.page import finite

    @settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(items=_hostile_items())
    def check(items):
        st = station()
        feed(st, scene_frames(1))
        for key, payload, att in items:
            try:
                st.handle(Received(key, payload, att, time.time_ns()))
            except (schema.SchemaError, ValueError):
                pass  # what the decode loop counts as a bad sample
        json.dumps(finite(st.snapshot()), allow_nan=False)
        for name in st.sources:
            for kind in ("color", "overlay", "labels", "depth", "masked_depth"):
                st.view_image(name, kind, None)

    check()
