"""Pure functions of edge.mavlink, without a runner or a socket."""
from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from edge.mavlink import leafgrid, obstacle, rules
from edge.mavlink.signing import KeyFileError, load_key
from mavlink_helpers import known_arrays, known_intrinsics

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

UMAX = 65535
# Hand computation for the known camera (fx = 100, cx = 31.5, W = 64), 8 sectors:
# field of view from atan(-32/100) to atan(32/100) = +-17.7447 deg, increment 35.4893 / 8 = 4.43617 deg.
# Sector edges in pixels: u = 31.5 + 100 tan(edge angle) = 7.85, 15.89, 23.74, 31.5, 39.26, ... so
# sector j holds exactly columns 8j .. 8j+7.
HALF_FOV = math.degrees(math.atan(0.32))
INC = 2 * HALF_FOV / 8
OFFSET = -HALF_FOV + INC / 2
# wood-only, min 30 cm, max 1000 cm, clear = 1001, unseen = 65535:
EXPECTED_WOOD = [250, 180, 1001, 1001, 30, UMAX, 1001, 300 + 9]


def geometry(yaw=0.0, n=8):
    return obstacle.sector_geometry(known_intrinsics(), n, yaw)


def test_sector_geometry_matches_hand_computation():
    g = geometry()
    assert g.increment_deg == pytest.approx(INC, abs=1e-9)
    assert g.angle_offset_deg == pytest.approx(OFFSET, abs=1e-9)
    assert g.column_sector.tolist() == [j for j in range(8) for _ in range(8)]
    assert g.forward_sector() == 4  # angle 0 is the left edge of sector 4 (columns 32..39)
    turned = geometry(yaw=90.0)
    assert turned.angle_offset_deg == pytest.approx(90.0 + OFFSET)
    assert turned.forward_sector() is None  # looking right: nothing straight ahead


def test_sector_distances_robust_minimum_by_hand():
    depth, lab = known_arrays()
    dist, seen = obstacle.sector_distances(depth, lab, known_intrinsics(), geometry(), obstacle.WOOD_IDS["tree6"],
                                           band=(0.25, 0.75), percentile=5.0, min_pixels=4)
    # 192 pixels per sector in the band; the 5th percentile ('lower') is the 10th smallest: index floor(0.05*191)=9
    assert dist[0] == pytest.approx(2.5, abs=1e-6)
    assert dist[1] == pytest.approx(1.8, abs=1e-6)  # the three flying pixels at 0.5 m are outvoted
    assert math.isnan(dist[2])  # leaf is no obstacle by default
    assert math.isnan(dist[3])  # 3 twig pixels < min_pixels
    assert dist[4] == pytest.approx(0.1, abs=1e-6)
    assert math.isnan(dist[5]) and not seen[5]  # no valid depth at all
    assert dist[6] == pytest.approx(12.0, abs=1e-6)  # the 1 m trunk outside the band does not count
    assert dist[7] == pytest.approx(3.09, abs=1e-6)  # 3.00 + 0.01 * 9
    assert seen.tolist() == [True] * 5 + [False] + [True] * 2


def test_encoding_follows_the_rules_and_the_hand_values():
    depth, lab = known_arrays()
    g = geometry()
    dist, seen = obstacle.sector_distances(depth, lab, known_intrinsics(), g, obstacle.WOOD_IDS["tree6"])
    cm = obstacle.encode_distances(dist, seen, 30, 1000)
    assert cm == EXPECTED_WOOD + [UMAX] * 64
    msg = obstacle.obstacle_message(123, g, cm, 30, 1000)
    assert msg.frame == 12 and msg.increment == 5 and msg.increment_f == pytest.approx(INC)
    assert rules.check_obstacle_distance(msg.to_dict()) == []
    # the same sectors with clear = UINT16_MAX
    assert obstacle.encode_distances(dist, seen, 30, 1000, "uint16_max")[:8] == [250, 180, UMAX, UMAX, 30, UMAX, UMAX, 309]


def test_wood_plus_leaf_and_range_metric():
    depth, lab = known_arrays()
    intr = known_intrinsics()
    ids = obstacle.WOOD_IDS["tree6"] + obstacle.LEAF_IDS["tree6"]
    dist, seen = obstacle.sector_distances(depth, lab, intr, geometry(), ids)
    assert obstacle.encode_distances(dist, seen, 30, 1000)[:8] == [250, 180, 120, 1001, 30, UMAX, 1001, 309]
    # range = z * sqrt(1 + ((u - cx)/fx)^2); sector 0's nearest column is u = 7: 2.5 * sqrt(1 + 0.245^2) = 2.5739
    dist_r, _ = obstacle.sector_distances(depth, lab, intr, geometry(), obstacle.WOOD_IDS["tree6"], metric="range")
    assert obstacle.encode_distances(dist_r, seen, 30, 1000)[0] == 257
    # 4-class labels: wood = 2, leaf = 3
    four = np.where(lab == 5, 3, np.where(np.isin(lab, (2, 3, 4)), 2, lab)).astype(np.uint8)
    d4, s4 = obstacle.sector_distances(depth, four, intr, geometry(), obstacle.WOOD_IDS["tree4"])
    assert obstacle.encode_distances(d4, s4, 30, 1000)[:8] == EXPECTED_WOOD


def test_bad_inputs_are_named():
    depth, lab = known_arrays()
    with pytest.raises(ValueError, match="sectors"):
        geometry(n=73)
    with pytest.raises(ValueError, match="band"):
        obstacle.band_rows(48, (0.6, 0.4))
    with pytest.raises(ValueError, match="48x64"):
        obstacle.sector_distances(depth[:10], lab, known_intrinsics(), geometry(), (2,))


def ok_msg(**kw):
    d = [UMAX] * 72
    d[:3] = [250, 1001, 30]
    m = dict(time_usec=5, sensor_type=0, distances=d, increment=5, min_distance=30, max_distance=1000,
             increment_f=4.4, angle_offset=-15.5, frame=12)
    m.update(kw)
    return m


@pytest.mark.parametrize("change, needle", [
    (dict(increment=0, increment_f=0.0), "increment"),
    (dict(increment_f=-1.0), "increment_f"),
    (dict(min_distance=0), "min_distance"),
    (dict(min_distance=1000, max_distance=30), "min_distance"),
    (dict(distances=[0] + [UMAX] * 71), "distances[0]"),
    (dict(distances=[20] + [UMAX] * 71), "distances[0]"),
    (dict(distances=[1500] + [UMAX] * 71), "distances[0]"),
    (dict(distances=[UMAX] * 72), "no element"),
    (dict(distances=[250] * 71), "72 values"),
    (dict(frame=0), "frame"),
    (dict(angle_offset=float("nan")), "angle_offset"),
    (dict(time_usec=0), "time_usec"),
    # at 10 degrees ArduPilot reads 36 elements: a reading at index 40 would be lost
    (dict(increment_f=10.0, distances=[250] + [UMAX] * 39 + [250] + [UMAX] * 31), "distances[40]"),
])
def test_rules_checker_catches_each_rule(change, needle):
    assert rules.check_obstacle_distance(ok_msg()) == []
    bad = rules.check_obstacle_distance(ok_msg(**change))
    assert bad and any(needle in b for b in bad), bad


def test_rules_stream_order_and_increment_fallback():
    assert rules.sectors_read(ok_msg(increment_f=0.0, increment=5)) == 72
    assert rules.sectors_read(ok_msg(increment_f=20.0)) == 18
    assert rules.check_stream([ok_msg(time_usec=10), ok_msg(time_usec=9)]) == [
        "message 1: time_usec went backwards (9 < 10)"]


def test_leaf_grid_fractions_and_bytes_by_hand():
    _, lab = known_arrays()
    g = leafgrid.leaf_grid(lab, 16, 12, obstacle.WOOD_IDS["tree6"], obstacle.LEAF_IDS["tree6"], seq=300)
    cells = leafgrid.quantize(g).reshape(12, 16)
    expect = np.zeros((12, 16), np.uint8)
    expect[3:9, [0, 1, 2, 3, 8, 9, 14, 15]] = 0x0F  # 4x4-pixel cells: band rows 12..35 = cell rows 3..8
    expect[3:9, 4:6] = 0xF0  # leaf
    expect[:, 12:14] = 0x0F  # trunk over the whole height
    expect[5, 6] = 0x03  # 3 of 16 twig pixels: 3/16 * 15 = 2.81 -> 3
    assert (cells == expect).all()
    assert g.wood[5, 6] == pytest.approx(3 / 16) and g.free[5, 6] == pytest.approx(13 / 16)
    chunks = leafgrid.encode(g)
    assert [len(c) for c in chunks] == [128, 80]
    assert chunks[0][:8] == bytes([1, 300 % 256, 0, 2, 16, 12, 0, 0])
    assert chunks[1][:8] == bytes([1, 44, 1, 2, 16, 12, 120, 0])
    assert chunks[0][8:] + chunks[1][8:] == expect.tobytes()


def test_leaf_grid_round_trip_unknown_cells_and_reassembly():
    rng = np.random.default_rng(3)
    lab = rng.integers(0, 6, (48, 64)).astype(np.uint8)
    lab[:8, :8] = 255  # void: two unknown cells
    g = leafgrid.leaf_grid(lab, 16, 12, (2, 3, 4), (5,), seq=9)
    asm = leafgrid.GridAssembler()
    chunks = leafgrid.encode(g)
    assert asm.add(chunks[1]) is None  # order does not matter
    back = asm.add(chunks[0])
    assert back is not None and back.seq == 9 and back.shape == (12, 16)
    assert np.isnan(back.leaf[:2, :2]).all() and int((~back.known).sum()) == 4
    k = g.known
    assert np.abs(back.leaf[k] - g.leaf[k]).max() <= 1 / 15 and np.abs(back.wood[k] - g.wood[k]).max() <= 1 / 15
    assert np.allclose(back.leaf[k] + back.wood[k] + back.free[k], 1.0)
    # a lost chunk: the next grid replaces the incomplete one, never mixes with it
    g2 = leafgrid.leaf_grid(lab, 16, 12, (2, 3, 4), (5,), seq=10)
    assert asm.add(leafgrid.encode(g2)[0]) is None
    assert asm.add(chunks[1]) is None and asm.incomplete == 1


def test_leaf_grid_decoder_rejects_foreign_payloads():
    with pytest.raises(leafgrid.GridDecodeError, match="version 2"):
        leafgrid.decode_chunk(bytes([2, 0, 0, 1, 16, 12, 0, 0]) + bytes(10))
    with pytest.raises(leafgrid.GridDecodeError, match="header"):
        leafgrid.decode_chunk(b"\x01\x00")
    with pytest.raises(leafgrid.GridDecodeError, match="inconsistent"):
        leafgrid.decode_chunk(bytes([1, 0, 3, 2, 16, 12, 0, 0]))
    with pytest.raises(leafgrid.GridDecodeError, match="leaf \\+ wood"):
        leafgrid.cells_to_grid(np.array([0x9A], np.uint8), 1, 1)


def test_frame_fractions_by_hand():
    _, lab = known_arrays()
    leaf, wood = leafgrid.frame_fractions(lab, (2, 3, 4), (5,))
    # wood: 192 + 192 + 3 + 192 + 48*8 + 192 = 1155 of 3072 pixels; leaf: 192
    assert (leaf, wood) == (192 / 3072, 1155 / 3072)
    assert all(math.isnan(x) for x in leafgrid.frame_fractions(np.full((4, 4), 255, np.uint8), (2,), (5,)))


def test_key_files(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex() + "\n")
    (tmp_path / "phrase").write_text("orchard drone\n")
    assert load_key(tmp_path / "raw") == raw
    assert load_key(tmp_path / "hex") == raw
    assert load_key(tmp_path / "phrase") == hashlib.sha256(b"orchard drone").digest()
    (tmp_path / "two").write_text("secret one\nsecret two\n")
    with pytest.raises(KeyFileError) as e:
        load_key(tmp_path / "two")
    assert "secret" not in str(e.value) and "two" in str(e.value)
    with pytest.raises(KeyFileError, match="not found"):
        load_key(tmp_path / "missing")


def test_monitor_lines_read_back_the_hints():
    from edge.mavlink.monitor import describe

    fields = ok_msg()
    ev = {"type": "OBSTACLE_DISTANCE", "src": [1, 196], "fields": fields, "age_ms": 12.0,
          "violations": rules.check_obstacle_distance(fields)}
    line = describe(ev)
    # readings 250 at -15.5 deg and 30 at -15.5 + 2 * 4.4 = -6.7 deg; 1001 means clear
    assert "nearest 0.30 m at -6.7 deg" in line and "rules ok" in line and "1:196" in line
    bad = dict(ev, violations=["frame: expected 12"])
    assert "RULES BROKEN: frame: expected 12" in describe(bad)
    _, lab = known_arrays()
    g = leafgrid.leaf_grid(lab, 16, 12, (2, 3, 4), (5,), seq=4)
    art = describe({"type": "LEAF_GRID", "src": [1, 196], "seq": 4, "cols": 16, "rows": 12,
                    "leaf": g.leaf.tolist(), "wood": g.wood.tolist(), "free": g.free.tolist()})
    rows = art.splitlines()[1:]
    assert rows[0] == "............##.." and rows[3] == "####**..##..####"


def test_a_clear_view_is_sent_as_max_plus_one_by_default():
    """OBSTACLE_DISTANCE's definition: nothing within range is max_distance + 1; UINT16_MAX only where
    the sector had no valid depth. The default config sends a view of leaves only (no wood)."""
    from edge.frame import Frame, Intrinsics
    from edge.mavlink.rules import check_obstacle_distance
    from edge.stage import StageContext
    from edge.stages.mavlink_sink import MavlinkConfig, MavlinkSink

    intr = Intrinsics(fx=100.0, fy=100.0, cx=31.5, cy=23.5, width=64, height=48)
    depth = np.full((48, 64), 3.0, np.float32)
    depth[:, 56:] = np.nan  # the right-most sectors saw nothing
    leaf = np.full((48, 64), 5, np.uint8)
    counts = {}
    sink = MavlinkSink(MavlinkConfig(sectors=8))
    sink.ctx = StageContext("mavlink", count=lambda k, n=1: counts.__setitem__(k, counts.get(k, 0) + n))
    f = Frame.create(seq=1, source_id="t", intrinsics=intr, rgb=np.zeros((48, 64, 3), np.uint8), depth=depth,
                     t_capture_ns=10**9).derive(labels=leaf)
    msg = sink.obstacle_message(f)
    assert msg is not None and check_obstacle_distance(msg.to_dict()) == []
    assert msg.distances[:7] == [1001] * 7 and msg.distances[7] == UMAX and set(msg.distances[8:]) == {UMAX}
    # nothing looked at, nothing sent
    blind = Frame.create(seq=2, source_id="t", intrinsics=intr, rgb=np.zeros((48, 64, 3), np.uint8),
                         depth=np.full((48, 64), np.nan, np.float32), t_capture_ns=10**9).derive(labels=leaf)
    assert sink.obstacle_message(blind) is None and counts["nothing_seen"] == 1


def test_message_builders_encode_what_the_autopilot_decodes():
    from pymavlink.dialects.v20 import common as mavlink2

    from edge.mavlink import messages
    from edge.mavlink.obstacle import ObstacleDistance

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER)
    parser = mavlink2.MAVLink(None)

    def roundtrip(build):
        return parser.decode(bytearray(build(mav).pack(mav)))

    hb = roundtrip(messages.heartbeat())
    assert hb.get_type() == "HEARTBEAT" and hb.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_INVALID and hb.system_status == mavlink2.MAV_STATE_ACTIVE
    dists = [150] * 24 + [65535] * 48
    od = roundtrip(messages.obstacle_distance(ObstacleDistance(
        time_usec=123, sensor_type=0, distances=dists, increment=3, min_distance=20, max_distance=800,
        increment_f=2.5, angle_offset=-30.0, frame=mavlink2.MAV_FRAME_BODY_FRD)))
    assert od.get_type() == "OBSTACLE_DISTANCE" and list(od.distances) == dists
    assert (od.min_distance, od.max_distance, od.angle_offset, od.frame) == (20, 800, -30.0, mavlink2.MAV_FRAME_BODY_FRD)
    ds = roundtrip(messages.distance_sensor(2**32 + 5, 20, 800, 333, 0.5, 0.25))
    assert (ds.time_boot_ms, ds.current_distance, ds.orientation) == (5, 333, mavlink2.MAV_SENSOR_ROTATION_NONE)
    nv = roundtrip(messages.named_value_float(7, b"leaf_frac", 0.25))
    assert nv.name == "leaf_frac" and nv.value == 0.25
    tu = roundtrip(messages.tunnel(1, 2, 42, b"\x01\x02\x03"))
    assert (tu.payload_length, list(tu.payload[:4]), len(tu.payload)) == (3, [1, 2, 3, 0], 128)
    with pytest.raises(ValueError, match="at most 128"):
        messages.tunnel(1, 2, 42, bytes(129))
    with pytest.raises(ValueError, match="at most 10 bytes"):
        messages.named_value_float(0, b"much_too_long", 1.0)


def _simulate_schedule(frame_hz: float, rate_hz: float, seconds: float, start: float):
    """The sender's rule (edge.stages.mavlink_sink._send_due) on a virtual clock: it wakes at each
    frame's arrival and at the time RateSchedule.next_send names for the frame it holds, and sends
    that frame when it may. Returns (send time, arrival time of the frame sent) pairs."""
    from edge.stages.mavlink_sink import RateSchedule

    kind = "OBSTACLE_DISTANCE"
    schedule = RateSchedule({kind: 1.0 / rate_hz}, start)
    arrivals = [start + 0.0037 + k / frame_hz for k in range(int(seconds * frame_hz))]
    sends, held, i = [], None, 0
    while i < len(arrivals):
        wake = schedule.next_send(kind, held[1]) if held and schedule.used[kind] != held else None
        if wake is not None and wake < arrivals[i]:
            now = wake
        else:
            now, held = arrivals[i], (i, arrivals[i])
            i += 1
        if schedule.used[kind] != held and now >= schedule.next_send(kind, held[1]):
            schedule.claim(kind, held, now)
            sends.append((now, held[1]))
    return sends


@pytest.mark.parametrize("start", [0.0, 0.011, 0.029, 0.05])
def test_hints_at_half_the_frame_rate_go_out_as_their_frame_arrives(start):
    sends = _simulate_schedule(30.0, 15.0, 10.0, start)
    assert 149 <= len(sends) <= 151  # the fixed rate, whatever the phase of the first slot
    waits = [t - arrived for t, arrived in sends]
    assert max(waits[2:]) < 1e-9  # after the first slot, each goes out the moment its frame arrives


def test_hint_rate_is_exact_and_never_bursts_with_fast_frames():
    sends = _simulate_schedule(100.0, 15.0, 10.0, 0.0)
    assert 149 <= len(sends) <= 151
    gaps = np.diff([t for t, _ in sends])
    # two sends are at least half a period apart, less the lateness of a frame after its slot
    assert gaps.min() >= 0.5 / 15.0 - 1 / 100.0
    assert np.median(gaps) == pytest.approx(1 / 15.0, abs=0.011)


def test_hints_slower_frames_than_the_rate_each_go_out_once():
    sends = _simulate_schedule(10.0, 15.0, 10.0, 0.0)
    assert len(sends) == 100
    assert all(t == arrived for t, arrived in sends)
