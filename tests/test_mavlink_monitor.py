"""`arborseg mavlink monitor`: link status (heartbeat, loss, rates), enum names, readable and JSON output.

LinkStats gets made-up arrival times (exact numbers); the CLI runs as its own process against a
real pymavlink sender on loopback whose sequence numbers skip on purpose.
"""
from __future__ import annotations

import json
import os
import subprocess
import time

import pytest

from conftest import PY, ROOT
from mavlink_helpers import free_port
from edge.mavlink.monitor import LinkStats, describe, flag_names, format_status

S = 1_000_000_000  # ns per second
SRC = (1, 196)


def test_loss_counts_sequence_gaps_across_the_wrap_and_not_duplicates():
    st = LinkStats(window_s=5, lost_after_s=3)
    t = 0
    for seq in [250, 251, 253, 254, 255, 0, 1, 5, 5, 6]:  # lost 252, 2, 3, 4; one duplicate 5
        st.add(SRC, "OBSTACLE_DISTANCE", seq, t)
        t += S // 20
    snap = st.snapshot(t)
    (s,) = snap["sources"]
    assert (s["received"], s["lost"], s["duplicates"]) == (10, 4, 1)
    assert s["loss_pct"] == pytest.approx(100 * 4 / 14, abs=0.01)


def test_after_a_silence_the_sequence_restarts_without_counting_loss():
    st = LinkStats(window_s=5, lost_after_s=1)
    st.add(SRC, "HEARTBEAT", 10, 0)
    st.add(SRC, "HEARTBEAT", 11, S // 2)
    st.add(SRC, "HEARTBEAT", 0, 3 * S)  # the sender restarted, 2.5 s later: no 244 lost packets
    st.add(SRC, "HEARTBEAT", 3, 3 * S + S // 2)  # but a gap within the live link counts
    assert st.snapshot(3 * S + S // 2)["sources"][0]["lost"] == 2


def test_rates_over_the_window_and_fading_when_a_stream_stops():
    st = LinkStats(window_s=5, lost_after_s=3)
    seq = 0
    for k in range(150):  # 10 s of OBSTACLE_DISTANCE at 15 Hz, HEARTBEAT at 1 Hz
        t = k * S // 15
        st.add(SRC, "OBSTACLE_DISTANCE", seq % 256, t)
        seq += 1
        if k % 15 == 0:
            st.add(SRC, "HEARTBEAT", seq % 256, t, {"type": 18, "autopilot": 8, "system_status": 4})
            seq += 1
    last = 149 * S // 15
    r = st.snapshot(last)["sources"][0]["rates_hz"]
    assert r["OBSTACLE_DISTANCE"] == pytest.approx(15.0, rel=0.01)
    assert r["HEARTBEAT"] == pytest.approx(1.0, rel=0.01)
    assert st.snapshot(last + 2 * S)["sources"][0]["rates_hz"]["OBSTACLE_DISTANCE"] < 15 * 0.75  # fading
    assert "OBSTACLE_DISTANCE" not in st.snapshot(last + 6 * S)["sources"][0]["rates_hz"]  # gone after a window
    assert st.snapshot(last)["sources"][0]["lost"] == 0


def test_heartbeat_states_and_the_readable_block():
    st = LinkStats(window_s=5, lost_after_s=3)
    st.start(0)
    assert st.snapshot(2 * S)["state"] == "waiting"
    st.add((1, 1), "ATTITUDE", 0, 2 * S)
    assert st.snapshot(2 * S)["state"] == "no heartbeat"
    st.add(SRC, "HEARTBEAT", 0, 3 * S, {"type": 18, "autopilot": 8, "system_status": 4})
    up = st.snapshot(5 * S)
    assert up["state"] == "up"
    hb = [s for s in up["sources"] if s["src"] == [1, 196]][0]["heartbeat"]
    assert hb == {"state": "ok", "age_s": 2.0, "type": "ONBOARD_CONTROLLER", "autopilot": "INVALID",
                  "system_status": "ACTIVE"}
    lost = st.snapshot(6 * S + 1)
    assert lost["state"] == "lost"
    text = format_status({"url": "udpin:127.0.0.1:14550", **lost})
    lines = text.splitlines()
    assert lines[0] == ("link udpin:127.0.0.1:14550: LOST: no heartbeat for more than 3 s; "
                        "2 messages in 6.0 s, 0 bad")
    assert lines[1] == "  1:1 ?: no heartbeat yet; loss 0.0% (0 of 1); no messages in the window"
    assert lines[2] == ("  1:196 ONBOARD_CONTROLLER INVALID ACTIVE: HEARTBEAT LOST (3.0 s ago); loss 0.0% (0 of 1); "
                        "no messages in the window")


def test_enum_names_flags_and_other_messages():
    assert flag_names("MAV_MODE_FLAG", 129) == ["CUSTOM_MODE_ENABLED", "SAFETY_ARMED"]
    assert flag_names("MAV_MODE_FLAG", 0) == []
    hb = describe({"type": "HEARTBEAT", "src": [1, 1],
                   "fields": {"type": 2, "autopilot": 3, "system_status": 3, "base_mode": 217}})
    assert hb == ("1:1 HEARTBEAT QUADROTOR, ARDUPILOTMEGA, STANDBY, "
                  "mode CUSTOM_MODE_ENABLED|GUIDED_ENABLED|STABILIZE_ENABLED|MANUAL_INPUT_ENABLED|SAFETY_ARMED")
    other = describe({"type": "SYS_STATUS", "src": [1, 1], "fields": {"load": 500, "voltage_battery": 12600,
                      "onboard_control_sensors_present": 3}, "enums": {"onboard_control_sensors_present":
                                                                       ["3D_GYRO", "3D_ACCEL"]}})
    assert other == "1:1 SYS_STATUS load=500 voltage_battery=12600 onboard_control_sensors_present=3D_GYRO|3D_ACCEL"


def _monitor(port: int, *extra: str) -> subprocess.Popen:
    proc = subprocess.Popen([PY, "-m", "edge.cli.main", "mavlink", "monitor", f"udpin:127.0.0.1:{port}", *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.stderr.readline().startswith("listening on"), proc.communicate(timeout=10)
    return proc


def _send(port: int, seconds: float, hz: float = 20.0, skip_every: int = 10, heartbeat_until: float = 1e9) -> int:
    """OBSTACLE_DISTANCE at hz, HEARTBEAT each second until heartbeat_until; every skip_every-th
    packet the sequence number jumps by 2 (two packets 'lost'). Returns the number skipped."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=196,
                                   dialect="ardupilotmega")
    t0 = time.monotonic()
    k = skipped = 0
    next_hb = t0
    try:
        while (now := time.monotonic()) - t0 < seconds:
            if k and k % skip_every == 0:  # before a send, so the receiver sees every gap
                c.mav.seq = (c.mav.seq + 2) % 256
                skipped += 2
            if now >= next_hb and now - t0 < heartbeat_until:
                c.mav.heartbeat_send(18, 8, 0, 0, 4)
                next_hb += 1.0
            c.mav.obstacle_distance_send(time.monotonic_ns() // 1000, 0, [250] * 8 + [65535] * 64, 5, 30, 1000,
                                         4.4, -15.5, 12)
            k += 1
            time.sleep(max(0.0, t0 + k / hz - time.monotonic()))
    finally:
        c.close()
    return skipped


@pytest.mark.slow
def test_monitor_json_status_reports_rate_loss_and_a_lost_heartbeat():
    port = free_port()
    proc = _monitor(port, "--json", "--status", "0.5", "--lost-after", "1.2", "--duration", "4.5")
    # 3 s of hints; the last heartbeat goes out in the first second and a half
    skipped = _send(port, 3.0, hz=20.0, skip_every=10, heartbeat_until=1.5)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    lines = [json.loads(x) for x in out.splitlines()]
    statuses = [x for x in lines if x["type"] == "STATUS"]
    summary = lines[-1]
    assert summary["type"] == "SUMMARY" and len(statuses) >= 6
    src = summary["link"]["sources"][0]
    assert src["src"] == [1, 196]
    # loopback drops nothing: the loss is exactly the sequence numbers the sender skipped
    assert src["lost"] == skipped and src["received"] == summary["counts"]["OBSTACLE_DISTANCE"] + \
        summary["counts"]["HEARTBEAT"]
    od = [x for x in lines if x["type"] == "OBSTACLE_DISTANCE"]
    assert od[0]["enums"] == {"sensor_type": "LASER", "frame": "BODY_FRD"} and "mav_seq" in od[0]
    live = [s for s in statuses if s["sources"] and s["state"] == "up" and s["elapsed_s"] > 1.5]
    rates = sorted(s["sources"][0]["rates_hz"]["OBSTACLE_DISTANCE"] for s in live)
    assert rates and 14 < rates[len(rates) // 2] < 24  # 20 Hz sent; a loaded box may delay the sender
    states = [s["state"] for s in statuses]
    assert "up" in states and states[-1] == "lost"  # no heartbeat since ~1 s, lost after 1.2 s
    assert statuses[-1]["sources"][0]["heartbeat"]["state"] == "lost"


@pytest.mark.slow
def test_monitor_text_is_readable_and_silence_exits_1():
    port = free_port()
    proc = _monitor(port, "--status", "0.5", "--duration", "2.5")
    _send(port, 1.5, hz=10.0, skip_every=1000)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "{" not in out  # lines of text, not dicts
    assert "1:196 HEARTBEAT ONBOARD_CONTROLLER, INVALID, ACTIVE" in out
    assert "1:196 OBSTACLE_DISTANCE 8 sectors from -15.5 deg by 4.40 deg: nearest 2.50 m at -15.5 deg; LASER in " \
           "BODY_FRD;" in out
    blocks = [x for x in out.splitlines() if x.startswith("  1:196 ONBOARD_CONTROLLER INVALID ACTIVE: heartbeat")]
    assert blocks and any("OBSTACLE_DISTANCE" in b and " Hz" in b and "loss 0.0%" in b for b in blocks), out
    assert "received: OBSTACLE_DISTANCE" in err

    quiet = subprocess.run([PY, "-m", "edge.cli.main", "mavlink", "monitor", f"udpin:127.0.0.1:{free_port()}",
                            "--duration", "0.6"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert quiet.returncode == 1
    assert quiet.stderr.strip().splitlines()[-1].startswith("arborseg: mavlink monitor: nothing received on udpin:")
    assert "Traceback" not in quiet.stderr
