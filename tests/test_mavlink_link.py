"""The mavlink sink against real pymavlink endpoints in other processes (loopback only).

Every listener is `arborseg mavlink monitor --json` in its own process; every
OBSTACLE_DISTANCE it receives is checked against ArduPilot's rules (edge.mavlink.rules).
"""
from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from edge.config import ConfigError, load_config
from edge.mavlink import rules
from edge.stages.mavlink_sink import MavlinkSink
from edge.stage import StageContext
from mavlink_helpers import KnownFrameSource, Listener, free_port, of_type, run_sink, sink_config

import math

UMAX = 65535
HALF_FOV = math.degrees(math.atan(0.32))  # see test_mavlink_pure for the hand computation
INC = 2 * HALF_FOV / 8
EXPECTED_WOOD = [250, 180, 1001, 1001, 30, UMAX, 1001, 309] + [UMAX] * 64


def assert_all_accepted(events):
    ods = of_type(events, "OBSTACLE_DISTANCE")
    assert ods, "no OBSTACLE_DISTANCE received"
    for e in ods:
        assert e["violations"] == [], e["violations"]
    assert rules.check_stream([e["fields"] for e in ods]) == []
    return ods


def expected_grid_bytes():
    g = np.zeros((12, 16), np.uint8)
    g[3:9, [0, 1, 2, 3, 8, 9, 14, 15]] = 0x0F
    g[3:9, 4:6] = 0xF0
    g[:, 12:14] = 0x0F
    g[5, 6] = 0x03
    return g.tobytes()


@pytest.mark.slow
def test_listener_gets_the_hand_computed_hints():
    port = free_port()
    lis = Listener(f"udpin:127.0.0.1:{port}", duration=4.0)
    cfg = sink_config(url=f"udpout:127.0.0.1:{port}", distance_sensor=True)
    sink, summary = run_sink(cfg, KnownFrameSource(frames=75, fps=30.0))
    events, summ = lis.result()
    counters = summary["stages"]["mavlink"]["counters"]

    ods = assert_all_accepted(events)
    assert len(ods) == counters["obstacle_distance_sent"]  # nothing lost on loopback, nothing extra
    for e in ods:
        f = e["fields"]
        assert e["src"] == [1, 196]
        assert f["distances"] == EXPECTED_WOOD
        assert f["increment_f"] == pytest.approx(INC, abs=1e-5)
        assert f["angle_offset"] == pytest.approx(-HALF_FOV + INC / 2, abs=1e-5)
        assert (f["min_distance"], f["max_distance"], f["frame"], f["increment"]) == (30, 1000, 12, 5)
        assert e["age_ms"] >= 0  # time_usec is the capture stamp, never in the future
    # The sink never sends a hint older than max_age_ms (500; its skip is tested below); the
    # listener's age adds its own receive delay, which on a loaded 2-core box reached 504 ms
    # once, so the bound holds for the median here, not for every message.
    ages = sorted(e["age_ms"] for e in ods)
    assert ages[len(ages) // 2] < 500
    # 2.5 s of frames at a 15 Hz send rate: never above the rate (each frame is sent at most once)
    assert 5 <= len(ods) <= 40
    hb = of_type(events, "HEARTBEAT")
    assert hb and all(h["src"] == [1, 196] and h["fields"]["type"] == 18 and h["fields"]["autopilot"] == 8
                      and h["fields"]["system_status"] == 4 for h in hb)
    nvf = {e["fields"]["name"]: e["fields"]["value"] for e in of_type(events, "NAMED_VALUE_FLOAT")}
    assert nvf["leaf_frac"] == pytest.approx(192 / 3072, abs=1e-6)
    assert nvf["wood_frac"] == pytest.approx(1155 / 3072, abs=1e-6)
    ds = of_type(events, "DISTANCE_SENSOR")
    # forward (angle 0) is sector 4: trunk at 0.10 m, clamped to min_distance
    assert ds and all(d["fields"]["current_distance"] == 30 and d["fields"]["orientation"] == 0 for d in ds)
    tunnels = of_type(events, "TUNNEL")
    assert tunnels and all(t["fields"]["payload_type"] == 32800 for t in tunnels)
    grids = of_type(events, "LEAF_GRID")
    assert grids
    g = grids[-1]
    assert (g["cols"], g["rows"]) == (16, 12)
    wood = np.array(g["wood"])
    assert wood[3, 0] == 1.0 and wood[0, 12] == 1.0 and wood[5, 6] == pytest.approx(3 / 15) and wood[0, 0] == 0
    assert np.array(g["leaf"])[3, 4] == 1.0
    t0 = [t for t in tunnels if t["fields"]["payload"][2] == 0][-1]["fields"]
    t1 = [t for t in tunnels if t["fields"]["payload"][2] == 1][-1]["fields"]
    assert (t0["payload_length"], t1["payload_length"]) == (128, 80)
    assert bytes(t0["payload"][8:128]) + bytes(t1["payload"][8:80]) == expected_grid_bytes()
    assert counters.get("send_errors", 0) == 0 and summ["bad_data"] == {}


@pytest.mark.slow
def test_wood_plus_leaf_and_no_fresh_frames_means_no_obstacle_messages():
    port = free_port()
    lis = Listener(f"udpin:127.0.0.1:{port}", duration=3.5)
    cfg = sink_config(url=f"udpout:127.0.0.1:{port}", obstacles="wood+leaf")
    run_sink(cfg, KnownFrameSource(frames=20, fps=20.0))
    # then frames that are 600 ms old on arrival: only heartbeats go out
    sink, summary = run_sink(cfg, KnownFrameSource(frames=30, fps=20.0, age_s=0.6))
    events, _ = lis.result()
    ods = assert_all_accepted(events)
    assert all(e["fields"]["distances"][:8] == [250, 180, 120, 1001, 30, UMAX, 1001, 309] for e in ods)
    c = summary["stages"]["mavlink"]["counters"]
    assert c.get("obstacle_distance_sent", 0) == 0 and c["stale_skipped"] > 0 and c["heartbeat_sent"] >= 1


@pytest.mark.slow
def test_heartbeat_flows_without_frames():
    port = free_port()
    lis = Listener(f"udpin:127.0.0.1:{port}", duration=2.6)
    sink = MavlinkSink(sink_config(url=f"udpout:127.0.0.1:{port}"))
    sink.open(StageContext("mavlink"))
    time.sleep(2.2)
    sink.close()
    events, _ = lis.result()
    assert len(of_type(events, "HEARTBEAT")) >= 2
    assert not of_type(events, "OBSTACLE_DISTANCE")


@pytest.mark.slow
@pytest.mark.parametrize("signed", [False, True])
def test_mavproxy_routes_our_stream(tmp_path, signed):
    a, b = free_port(), free_port()
    key = tmp_path / "link.key"
    key.write_text("shared passphrase\n")
    lis = Listener(f"udpin:127.0.0.1:{b}", 6.0, *(("--key", str(key)) if signed else ()))
    mavproxy = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
    proxy = subprocess.Popen(
        [sys.executable, mavproxy, f"--master=udpin:127.0.0.1:{a}", f"--out=udpout:127.0.0.1:{b}", "--daemon",
         "--nowait", "--no-state", "--mav20", "--default-modules=", "--source-system=255"],
        cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        _wait_until_mavproxy_sees_us(proxy, a)
        cfg = sink_config(url=f"udpout:127.0.0.1:{a}", key_file=str(key) if signed else "")
        _, summary = run_sink(cfg, KnownFrameSource(frames=90, fps=30.0))
        events, summ = lis.result()
    finally:
        proxy.send_signal(signal.SIGTERM)
        try:
            out = proxy.communicate(timeout=10)[0]
        except subprocess.TimeoutExpired:
            proxy.kill()
            out = proxy.communicate()[0]
    ods = assert_all_accepted(events)
    assert all(e["src"] == [1, 196] and e["fields"]["distances"] == EXPECTED_WOOD for e in ods), out[-2000:]
    sent = summary["stages"]["mavlink"]["counters"]["obstacle_distance_sent"]
    assert len(ods) == sent  # MAVProxy was forwarding before the first frame
    assert all(e["signature_ok"] for e in ods) == signed  # signed packets pass through MAVProxy unchanged
    assert of_type(events, "LEAF_GRID") and of_type(events, "HEARTBEAT")


def _wait_until_mavproxy_sees_us(proxy, port, timeout=30.0):
    """Heartbeats as 1:196 until MAVProxy prints that it detected us (it forwards from then on)."""
    import selectors

    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    primer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=196,
                                        dialect="ardupilotmega")
    sel = selectors.DefaultSelector()
    sel.register(proxy.stdout, selectors.EVENT_READ)
    seen = b""
    end = time.monotonic() + timeout
    try:
        while time.monotonic() < end:
            primer.mav.heartbeat_send(18, 8, 0, 0, 4)
            if sel.select(timeout=0.2):
                chunk = os.read(proxy.stdout.fileno(), 4096)
                seen += chunk
                if b"Detected vehicle 1:196" in seen:
                    return
                if not chunk:
                    break
    finally:
        primer.close()
        sel.close()
    raise AssertionError(f"MAVProxy never detected 1:196: {seen.decode(errors='replace')[-2000:]}")


@pytest.fixture
def keys(tmp_path):
    right, wrong = tmp_path / "right.key", tmp_path / "wrong.key"
    right.write_bytes(bytes(range(32)))
    wrong.write_text("not the right passphrase\n")
    os.chmod(right, 0o600)
    return right, wrong


@pytest.mark.slow
@pytest.mark.parametrize("listener_key, accepted", [("right", True), ("wrong", False), (None, True)])
def test_signed_stream(keys, listener_key, accepted):
    right, wrong = keys
    port = free_port()
    extra = () if listener_key is None else ("--key", str(right if listener_key == "right" else wrong))
    lis = Listener(f"udpin:127.0.0.1:{port}", 3.0, *extra)
    cfg = sink_config(url=f"udpout:127.0.0.1:{port}", key_file=str(right))
    _, summary = run_sink(cfg, KnownFrameSource(frames=45, fps=30.0))
    events, summ = lis.result()
    sent = summary["stages"]["mavlink"]["counters"]["obstacle_distance_sent"]
    assert sent > 10
    if accepted:
        ods = assert_all_accepted(events)
        assert len(ods) == sent
        if listener_key == "right":
            assert all(e["signature_ok"] for e in ods) and summ["signing"]["good"] >= sent
        else:  # a peer without signing reads signed messages and ignores the signature
            assert not any(e["signature_ok"] for e in ods)
    else:
        assert events == [] or all(e["type"] not in ("OBSTACLE_DISTANCE", "HEARTBEAT") for e in events)
        assert summ["signing"]["bad"] >= sent and summ["bad_data"]


@pytest.mark.slow
def test_unsigned_stream_is_rejected_by_a_signing_listener(keys):
    right, _ = keys
    port = free_port()
    lis = Listener(f"udpin:127.0.0.1:{port}", 2.5, "--key", str(right))
    _, summary = run_sink(sink_config(url=f"udpout:127.0.0.1:{port}"), KnownFrameSource(frames=30, fps=30.0))
    events, summ = lis.result()
    assert summary["stages"]["mavlink"]["counters"]["obstacle_distance_sent"] > 5
    assert not of_type(events, "OBSTACLE_DISTANCE") and not of_type(events, "HEARTBEAT")
    assert sum(n for reason, n in summ["bad_data"].items() if "signature" in reason) > 5, summ


def test_the_key_is_never_logged(keys, caplog):
    right, _ = keys
    caplog.set_level(logging.DEBUG)
    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", port))
        rx.settimeout(2.0)
        sink = MavlinkSink(sink_config(url=f"udpout:127.0.0.1:{port}", key_file=str(right)))
        sink.open(StageContext("mavlink", log=logging.getLogger("arborseg.mavlink")))
        packet = rx.recv(300)  # the first heartbeat, signed: 12 + 9 payload + 13 signature bytes
        sink.close()
    assert packet[0] == 0xFD and packet[2] & 0x01 and len(packet) == 10 + 9 + 2 + 13
    text = caplog.text + repr([r.args for r in caplog.records])
    key = bytes(range(32))
    assert str(right) in caplog.text  # says where the key came from ...
    assert key.hex() not in text and repr(key) not in text and key.hex()[:16] not in text  # ... never what it is


@pytest.mark.slow
def test_lost_tcp_peer_is_counted_and_reconnected():
    port = free_port(socket.SOCK_STREAM)
    cfg = sink_config(url=f"tcp:127.0.0.1:{port}", reconnect_max_s=0.5)
    counts: dict[str, int] = {}

    def count(k, n=1):
        counts[k] = counts.get(k, 0) + n

    sink = MavlinkSink(cfg)
    sink.open(StageContext("mavlink", count=count))  # nobody listens yet: open must not fail nor wait
    src = KnownFrameSource(frames=10_000, fps=30.0)
    src.open(None)
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:  # frames keep coming while the link is down
        sink.consume(src.read())
    assert counts.get("connect_errors", 0) >= 1 and counts.get("obstacle_distance_sent", 0) == 0
    lis = Listener(f"tcpin:127.0.0.1:{port}", 2.5)

    def feed(seconds):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            sink.consume(src.read())

    feed(2.3)
    first, _ = lis.result()  # the listener exits: the peer is gone
    assert len(assert_all_accepted(first)) >= 5
    feed(1.0)
    # found by the receive poll (peer closed) or by a failing send, whichever comes first
    assert counts.get("link_lost", 0) >= 1 and counts.get("send_errors", 0) + counts.get("recv_errors", 0) >= 1
    lis2 = Listener(f"tcpin:127.0.0.1:{port}", 2.5)
    feed(2.3)
    second, _ = lis2.result()
    sink.close()
    assert counts.get("reconnects", 0) >= 1
    assert len(assert_all_accepted(second)) >= 5


def test_config_errors_name_the_key(tmp_path):
    def bad(text):
        with pytest.raises(ConfigError) as e:
            load_config(text=f'[graph]\nsource = "scene"\nsinks = ["mavlink"]\n[mavlink]\n{text}\n')
        return str(e.value)

    assert bad('url = "http://x"').startswith("mavlink.url:")
    assert bad("sectors = 100").startswith("mavlink.sectors:")
    assert bad('obstacles = "leaf"').startswith("mavlink.obstacles:")
    assert bad("fractions_rate_hz = 10.0").startswith("mavlink.fractions_rate_hz:")
    assert bad("max_age_ms = 900.0").startswith("mavlink.max_age_ms:")
    assert "not found" in bad(f'key_file = "{tmp_path}/none.key"')
    cfg = load_config(text='[graph]\nsource = "scene"\nsinks = ["mavlink"]\n')
    assert cfg.stages["mavlink"].config.component_id == 196


def test_failed_sends_are_counted_not_raised():
    from edge.mavlink.link import Endpoint

    counts: dict[str, int] = {}
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        ep = Endpoint(f"tcp:127.0.0.1:{server.getsockname()[1]}", count=lambda k, n=1: counts.__setitem__(k, counts.get(k, 0) + n),
                      retry_min_s=10.0)
        assert ep.connect()
        peer, _ = server.accept()
        peer.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        peer.close()  # linger 0: the peer resets the connection
        time.sleep(0.1)
        results = [ep.send("HEARTBEAT", lambda mav: mav.heartbeat_encode(18, 8, 0, 0, 4)) for _ in range(5)]
        ep.close()
    assert results[0] is False and not any(results)
    assert counts["send_errors"] == 1 and counts["link_lost"] == 1
    assert counts["not_connected"] == 4  # the next try waits for the back-off: no busy reconnect loop


def test_config_and_help_stay_light():
    code = ("import sys\nfrom edge.config import load_config\n"
            "load_config(text='[graph]\\nsource = \"scene\"\\nsinks = [\"mavlink\"]\\n[mavlink]\\nurl = \"tcp:127.0.0.1:5760\"\\n')\n"
            "from edge.cli.main import build_parser\n"
            "try:\n    build_parser(only='mavlink').parse_args(['mavlink', 'monitor', '--help'])\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('pymavlink', 'torch', 'serial') if m in sys.modules]\n"
            "print('HEAVY', heavy)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert "HEAVY []" in p.stdout, p.stdout + p.stderr
    assert "udpin:127.0.0.1:14550" in p.stdout  # the monitor's help shows its loopback default


@pytest.mark.alone
@pytest.mark.slow
def test_bench_mavlink_json():
    from conftest import arborseg
    import json

    p = arborseg("bench", "mavlink", "--json", "--seconds", "2.5", "--size", "96x80", timeout=120)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    for key in ("name", "median_ms", "p99_ms", "fps"):
        assert key in r
    assert r["name"] == "mavlink" and r["rule_violations"] == 0
    assert r["received"]["OBSTACLE_DISTANCE"] == r["sink_counters"]["obstacle_distance_sent"] > 10
    # hints older than max_age_ms (500) are never sent; the fixed rate is a cap
    assert 0 < r["median_ms"] <= r["p99_ms"] <= 500 and r["fps"] <= 15.5


def test_predicted_labels_win_and_clean_depth_is_used():
    from mavlink_helpers import known_arrays, known_intrinsics
    from edge.frame import Frame

    depth, lab = known_arrays()
    f = Frame.create(seq=1, source_id="t", intrinsics=known_intrinsics(), rgb=np.zeros((48, 64, 3), np.uint8),
                     depth=depth, gt_labels=lab)
    counts: dict[str, int] = {}
    sink = MavlinkSink(sink_config())
    sink.ctx = StageContext("mavlink", count=lambda k, n=1: counts.__setitem__(k, counts.get(k, 0) + n))
    assert sink.obstacle_message(f).distances == EXPECTED_WOOD  # no prediction: ground truth
    pred = np.where(lab == 5, 2, lab).astype(np.uint8)  # the model calls the leaves wood
    with_pred = f.derive(labels=pred)
    assert sink.obstacle_message(with_pred).distances[2] == 120
    clean = np.where(np.isfinite(depth), depth, np.float32(4.0)).astype(np.float32)  # sector 5 filled in
    assert sink.obstacle_message(f.derive(depth_clean=clean)).distances[5] == 1001
    sink.cfg.use_gt_labels = False
    assert sink.obstacle_message(f) is None and counts["no_labels"] == 1
