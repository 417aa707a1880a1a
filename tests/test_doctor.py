"""`arborseg doctor`: its report on this machine, with a bad and a good bundle, real zenoh and MAVLink peers."""
import re
import socket
import subprocess
import sys
import textwrap
from importlib import metadata

import pytest

from edge.doctor import FAIL, OK, WARN, check_devices, check_serial, usb_devices

from conftest import PY, ROOT, arborseg
from tiny_model import make_bundle

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

LINE = re.compile(r"^(OK|WARN|FAIL) +(config|library|cpu|device|bundle|zenoh|mavlink): \S")


def free_port(kind=socket.SOCK_STREAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def report(p):
    """The status lines of a doctor run (fix lines folded into the line before)."""
    lines = []
    for ln in p.stdout.splitlines():
        if ln.startswith("     fix: "):
            lines[-1] += " | " + ln.strip()
        elif LINE.match(ln):
            lines.append(ln)
    return lines


def status_of(lines, area, text):
    hits = [ln.split()[0] for ln in lines if f" {area}: " in ln and text in ln]
    assert hits, (area, text, lines)
    return hits[0]


def write_config(tmp_path, bundle):
    cfg = tmp_path / "box.toml"
    cfg.write_text(textwrap.dedent(f"""
        [graph]
        source = "scene"
        stages = ["infer"]
        sinks = ["recorder"]
        [scene]
        width = 32
        height = 24
        [infer]
        bundle = "{bundle}"
        [recorder]
        out = "{tmp_path / 'rec'}"
    """))
    return cfg


def test_doctor_on_this_machine_reports_libraries_and_no_cameras(tmp_path):
    # the foundation graph (replay -> recorder): no model, no network peers to check
    cfg = tmp_path / "replay.toml"
    rec = tmp_path / "rec"
    cfg.write_text('[graph]\nsource = "recorded"\nsinks = ["recorder"]\n[recorded]\npath = "data/demo"\n'
                   f'[recorder]\nout = "{rec}"\n')
    p = arborseg("doctor", "--config", cfg, timeout=60)
    lines = report(p)
    assert lines and all(LINE.match(ln) for ln in lines), p.stdout
    # exit 1 exactly when a line FAILs
    assert p.returncode == (1 if any(ln.startswith("FAIL") for ln in lines) else 0), p.stdout
    assert status_of(lines, "config", f"{cfg}: recorded -> [recorder]") == OK
    for lib, dist in (("onnxruntime", "onnxruntime"), ("zenoh", "eclipse-zenoh"), ("pymavlink", "pymavlink"),
                      ("opencv", "opencv-python-headless")):
        assert status_of(lines, "library", f"{lib} {metadata.version(dist)} ({dist})") == OK
    try:
        metadata.version("pylibfreenect2")
    except metadata.PackageNotFoundError:
        line = next(ln for ln in lines if "pylibfreenect2 is not installed" in ln)
        assert line.startswith("WARN") and "fix: build libfreenect2 from source" in line
    cams = [d for d in usb_devices() if d.vendor in ("03e7", "045e")]
    if not cams:  # no cameras on this machine: it says so, and it is not a failure for this config
        assert status_of(lines, "device", "no USB camera found") == OK
    assert status_of(lines, "bundle", "no inference stage in this config") == OK
    assert p.stdout.splitlines()[-1] == f"{len(lines)} checks: {sum(ln.startswith('FAIL') for ln in lines)} failed, " \
                                        f"{sum(ln.startswith('WARN') for ln in lines)} warnings"


@pytest.mark.slow
def test_doctor_with_a_bad_bundle_fails_and_says_how_to_fix(tmp_path):
    bundle = tmp_path / "model"
    make_bundle(bundle, depth_channels=0)
    (bundle / "model.onnx").write_bytes(b"not an onnx file")
    p = arborseg("doctor", "--config", write_config(tmp_path, bundle), timeout=60)
    lines = report(p)
    assert p.returncode == 1
    line = next(ln for ln in lines if " bundle: " in ln)
    assert line.startswith(f"FAIL bundle: {bundle}/model.onnx: cannot load the ONNX model")
    assert "fix: install a model bundle" in line
    # a model.json that does not parse already fails the config itself
    (bundle / "model.json").write_text("{")
    p = arborseg("doctor", "--config", write_config(tmp_path, bundle), timeout=60)
    lines = report(p)
    assert p.returncode == 1
    assert status_of(lines, "config", f"infer: {bundle}/model.json: not valid JSON") == FAIL
    assert status_of(lines, "bundle", f"{bundle}/model.json: not valid JSON") == FAIL


@pytest.mark.slow
def test_doctor_with_a_good_bundle(tmp_path):
    import numpy as np

    from edge.infer.bundle import load_bundle
    from edge.infer.selftest import make_probe

    bundle = tmp_path / "model"
    make_bundle(bundle, depth_channels=0)
    p = arborseg("doctor", "--config", write_config(tmp_path, bundle), timeout=60)
    lines = report(p)
    what = f"{bundle}: tiny-0 (tiny-linear), 32x24 RGB, 6 classes, runs on CPUExecutionProvider"
    # without a self-test probe its numerics on this CPU are unchecked: a warning that says how to fix it
    assert status_of(lines, "bundle", what + "; no self-test probe") == WARN
    make_probe(load_bundle(bundle), np.random.default_rng(0).integers(0, 256, (24, 32, 3), dtype=np.uint8), None)
    lines = report(arborseg("doctor", "--config", write_config(tmp_path, bundle), timeout=60))
    assert status_of(lines, "bundle", what + "; self-test: 100.00 % of the probe's labels match the reference") == OK
    assert status_of(lines, "config", "scene -> infer -> [recorder]") == OK
    assert status_of(lines, "config", f"recorder.out {tmp_path / 'rec'}: writable") == OK


ZENOH_PEER = """
import sys, time, zenoh
zenoh.init_log_from_env_or("error")
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:%d"]')
with zenoh.open(c) as s:
    print("listening", flush=True)
    sys.stdin.read()  # until the test closes our stdin
"""


@pytest.mark.slow
def test_doctor_zenoh_reachable_and_unreachable():
    port = free_port()
    peer = subprocess.Popen([PY, "-c", ZENOH_PEER % port], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert peer.stdout.readline().strip() == "listening"
        p = arborseg("doctor", "--zenoh", f"tcp/127.0.0.1:{port}", "--timeout", "2", timeout=60)
        line = next(ln for ln in report(p) if " zenoh: " in ln)
        assert re.match(rf"OK   zenoh: tcp/127.0.0.1:{port}: session open in \d+ ms, 1 peer\(s\)/router\(s\) answer", line), line
    finally:
        peer.stdin.close()
        peer.wait(10)
    p = arborseg("doctor", "--zenoh", f"tcp/127.0.0.1:{port}", "--timeout", "1", timeout=60)
    line = next(ln for ln in report(p) if " zenoh: " in ln)
    assert line.startswith(f"FAIL zenoh: tcp/127.0.0.1:{port}: unreachable") and "fix: start the peer/router" in line
    assert p.returncode == 1


AUTOPILOT = """
import os, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
conn = mavutil.mavlink_connection("udpin:127.0.0.1:%d", source_system=1, source_component=1)
print("up", flush=True)
end = time.monotonic() + 30
while time.monotonic() < end:
    m = conn.recv_match(blocking=True, timeout=0.2)
    if m is not None and m.get_type() == "HEARTBEAT":
        # answer like an autopilot, to whoever spoke to us
        conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
"""


@pytest.mark.slow
def test_doctor_mavlink_heartbeat_and_silence():
    port = free_port(socket.SOCK_DGRAM)
    ap = subprocess.Popen([PY, "-c", AUTOPILOT % port], stdout=subprocess.PIPE, text=True)
    try:
        assert ap.stdout.readline().strip() == "up"
        p = arborseg("doctor", "--mavlink", f"udpout:127.0.0.1:{port}", "--timeout", "5", timeout=60)
        line = next(ln for ln in report(p) if " mavlink: " in ln)
        assert line == f"OK   mavlink: udpout:127.0.0.1:{port}: heartbeat from system 1 component 1 (QUADROTOR)", p.stdout
    finally:
        ap.kill()
        ap.wait(10)
    p = arborseg("doctor", "--mavlink", f"udpout:127.0.0.1:{port}", "--timeout", "1", timeout=60)
    line = next(ln for ln in report(p) if " mavlink: " in ln)
    assert line.startswith(f"FAIL mavlink: udpout:127.0.0.1:{port}: no heartbeat within 1 s") and "fix: " in line
    assert p.returncode == 1


def fake_sysfs(root, devices):
    """A /sys/bus/usb/devices tree: USB cameras cannot be plugged in here (hardware boundary)."""
    for name, (vendor, product, bus, dev) in devices.items():
        d = root / name
        d.mkdir(parents=True)
        for f, v in (("idVendor", vendor), ("idProduct", product), ("busnum", bus), ("devnum", dev)):
            (d / f).write_text(f"{v}\n")
    (root / "2-1:1.0").mkdir(parents=True)  # an interface directory: no ids, ignored
    return root


def test_device_detection_from_sysfs(tmp_path):
    root = fake_sysfs(tmp_path / "sys", {"2-1": ("03e7", "2485", 2, 5), "1-1": ("045e", "02c4", 1, 7),
                                         "1-2": ("046d", "c52b", 1, 3)})
    devs = {(d.vendor, d.product, d.node) for d in usb_devices(root)}
    assert devs == {("03e7", "2485", "/dev/bus/usb/002/005"), ("045e", "02c4", "/dev/bus/usb/001/007"),
                    ("046d", "c52b", "/dev/bus/usb/001/003")}
    lines = [c.line() for c in check_devices({"oakd"}, root, dev_prefix=str(tmp_path / "nodev"), probe=False)]
    assert lines == ["OK   device: OAK 03e7:2485 on USB bus 2 device 5", "OK   device: Kinect v2 045e:02c4 on USB bus 1 device 7"]
    empty = fake_sysfs(tmp_path / "empty", {})
    checks = check_devices({"kinect2"}, empty, probe=False)
    assert [(c.status, c.what) for c in checks] == [
        (FAIL, "no Kinect v2 (USB 045e:02c4/02d8) found; the config's source is 'kinect2'")]
    assert [c.status for c in check_devices(set(), empty, probe=False)] == [OK]


def test_serial_port_check():
    c = check_serial("/dev/ttyNOPE9,57600")
    assert c.status == FAIL and c.what == "serial port /dev/ttyNOPE9 does not exist"
    assert check_serial("udpout:127.0.0.1:14550") is None


def test_doctor_help_and_no_torch():
    p = subprocess.run([PY, "-c", "import sys; sys.modules['torch'] = None\nfrom edge.cli.main import main\n"
                        "sys.exit(main(['doctor', '--help']))"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 0 and "usage: arborseg doctor" in p.stdout and "--zenoh ENDPOINT" in p.stdout
