"""MAVProxy as the router: the hints of a running edge reach an autopilot-side listener and a
monitor at once (only one process can bind a UDP port, so the two cannot share 14550).

Real processes on loopback: `arborseg run` (analytic scene -> mavlink sink, no hardware) sends to
MAVProxy's master port; MAVProxy forwards to two --out ports; behind one a plain pymavlink
listener stands in for the autopilot, behind the other `arborseg mavlink monitor --json`.
"""
from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from conftest import PY, ROOT
from mavlink_helpers import Listener, free_port, of_type

RATE_HZ = 15.0
RUN_S = 3.0

# The autopilot's side: nothing of this project, only pymavlink. One JSON line per OBSTACLE_DISTANCE.
AUTOPILOT = r"""
import json, os, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
conn = mavutil.mavlink_connection(sys.argv[1], source_system=1, source_component=1, dialect="ardupilotmega")
print("listening", file=sys.stderr, flush=True)
end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    m = conn.recv_match(type="OBSTACLE_DISTANCE", blocking=True, timeout=0.2)
    if m is not None:
        print(json.dumps({"t_ns": time.monotonic_ns(), "time_usec": m.time_usec, "src": [m.get_srcSystem(),
              m.get_srcComponent()], "distances": list(m.distances)}), flush=True)
"""


def _bound(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def _wait_bound(port: int, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        if _bound(port):
            return
        time.sleep(0.05)
    raise AssertionError(f"nothing bound udp {port} (exit status {proc.poll()})")


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.terminate()
    try:
        out = proc.communicate(timeout=10)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        out = proc.communicate()[0]
    return out.decode(errors="replace") if isinstance(out, bytes) else (out or "")


@pytest.mark.slow
def test_mavproxy_fans_the_hints_out_to_an_autopilot_and_a_monitor(tmp_path):
    master, autopilot_port, monitor_port = free_port(), free_port(), free_port()
    listen_s = RUN_S + 30.0  # stopped once the edge is done
    autopilot = subprocess.Popen([PY, "-c", AUTOPILOT, f"udpin:127.0.0.1:{autopilot_port}", str(listen_s)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert autopilot.stderr.readline().strip() == "listening"
    monitor = Listener(f"udpin:127.0.0.1:{monitor_port}", listen_s)
    # read its output as it comes: a full pipe would stall the monitor behind the stream
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(monitor.proc.stdout), daemon=True)
    reader.start()
    mavproxy = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
    router = subprocess.Popen(
        [PY, mavproxy, f"--master=udpin:127.0.0.1:{master}", f"--out=udpout:127.0.0.1:{autopilot_port}",
         f"--out=udpout:127.0.0.1:{monitor_port}", "--daemon", "--non-interactive", "--nowait", "--no-state",
         "--mav20", "--default-modules=", "--source-system=255"],
        cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    cfg = tmp_path / "edge.toml"
    cfg.write_text(f"""
[graph]
source = "scene"
sinks = ["mavlink"]

[scene]
width = 64
height = 48
frames = 0
fps = 30
live = true

[mavlink]
url = "udpout:127.0.0.1:{master}"
obstacle_rate_hz = {RATE_HZ}
""")
    try:
        _wait_bound(master, router)
        run = subprocess.run([PY, "-m", "edge.cli.main", "run", "--config", str(cfg), "--duration", str(RUN_S),
                              "--json"], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        sent = json.loads(run.stdout)["stages"]["mavlink"]["counters"]["obstacle_distance_sent"]
        time.sleep(0.5)  # what is still in flight through the router
        monitor.proc.send_signal(signal.SIGINT)  # the monitor prints its summary when interrupted
        monitor.proc.wait(timeout=20)
        reader.join(timeout=10)
        ap_out = _stop(autopilot)
    finally:
        monitor.kill()
        _stop(autopilot)
        router_log = _stop(router)
    at_autopilot = [json.loads(x) for x in ap_out.splitlines()]
    *events, summary = [json.loads(x) for x in lines]
    assert summary["type"] == "SUMMARY"
    at_monitor = of_type(events, "OBSTACLE_DISTANCE")
    assert sent >= RUN_S * RATE_HZ * 0.5, run.stdout  # the edge produced hints at all
    # MAVProxy forwards once it has seen the edge's first heartbeat: at most the first second is missing
    for got in (at_autopilot, at_monitor):
        assert sent - RATE_HZ <= len(got) <= sent, (len(got), sent, router_log[-2000:])
    # both outputs carry the same stream: the same messages, from the edge's ids, unchanged
    assert [m["time_usec"] for m in at_autopilot] == [e["fields"]["time_usec"] for e in at_monitor]
    assert all(m["src"] == [1, 196] for m in at_autopilot) and all(e["src"] == [1, 196] for e in at_monitor)
    assert [m["distances"] for m in at_autopilot] == [e["fields"]["distances"] for e in at_monitor]
    assert all(e["violations"] == [] for e in at_monitor)
    t = [m["t_ns"] / 1e9 for m in at_autopilot]
    rate = (len(t) - 1) / (t[-1] - t[0])
    assert RATE_HZ * 0.6 < rate < RATE_HZ * 1.1, rate  # the configured rate, never above it
    (src,) = [s for s in summary["link"]["sources"] if s["src"] == [1, 196]]
    assert src["lost"] == 0 and src["heartbeat"]["type"] == "ONBOARD_CONTROLLER"
