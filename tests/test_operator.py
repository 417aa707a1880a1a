"""Runs that just work: fresh output folders, a finite replay that says it ended, one-line hints for a
missing extra, doctor right on the hardware-free default config."""
import socket
import subprocess

import pytest

from conftest import PY, ROOT, arborseg

# measures no time; runs the default config, whose zenoh listens on its fixed port, so it shares a
# worker with the other modules that do (`default-config`): `make test` runs it beside another module (pytest-xdist)
pytestmark = [pytest.mark.parallel, pytest.mark.xdist_group("default-config")]


def _free(kind=socket.SOCK_STREAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _outputs(tmp_path, run_dir=True):
    base = f"{tmp_path}/runs/{{run}}" if run_dir else str(tmp_path)
    return ["--set", f'zenoh.listen=["tcp/127.0.0.1:{_free()}"]',
            "--set", f'mavlink.url="udpout:127.0.0.1:{_free(socket.SOCK_DGRAM)}"',
            "--set", f'recorder.out="{base}/recording"', "--set", f'overlay.out="{base}/overlay"']


@pytest.mark.slow
def test_two_runs_in_a_row_write_fresh_folders_and_a_finite_replay_says_it_ended(tmp_path):
    for _ in range(2):
        p = arborseg("run", "--duration", "30", "--quiet", *_outputs(tmp_path), timeout=120)
        assert p.returncode == 0, p.stderr
        # data/demo is 48 frames at 30 Hz: the replay ends long before 30 s, and says so
        assert "note: the source 'synthetic' ended after 48 frames" in p.stderr
        assert "--set synthetic.loop=true repeats it" in p.stderr
    runs = sorted((tmp_path / "runs").iterdir())
    assert len(runs) == 2 and all((r / "recording" / "frames.jsonl").is_file() for r in runs)
    assert all(any((r / "overlay").iterdir()) for r in runs)


@pytest.mark.slow
def test_run_out_puts_every_file_sink_under_one_folder(tmp_path):
    out = tmp_path / "flight-3"
    p = arborseg("run", "--frames", "10", "--quiet", "--out", out, *_outputs(tmp_path)[:4], timeout=120)
    assert p.returncode == 0, p.stderr
    assert (out / "recorder" / "frames.jsonl").is_file() and (out / "overlay").is_dir()
    assert not (tmp_path / "runs").exists()


def test_a_missing_extra_is_one_line_with_the_install_command(tmp_path):
    code = ("import sys; sys.modules['torch'] = None\n"
            "from edge.cli.main import main\n"
            f"sys.exit(main(['train', '{ROOT / 'training/configs/edge_lite_async.toml'}']))")
    p = subprocess.run([PY, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "'torch', which is not installed" in lines[0] and "pip install -e '.[train]'" in lines[0]


@pytest.mark.slow
def test_doctor_on_the_default_config_passes_without_an_autopilot():
    p = arborseg("doctor", timeout=120)
    assert p.returncode == 0, p.stdout
    out = p.stdout
    assert "WARN mavlink: udpout:127.0.0.1:14550: no heartbeat" in out and "no autopilot is expected" in out
    assert "OK   zenoh: [zenoh] listens on tcp/127.0.0.1:7447: free to bind" in out
    assert "names no endpoint" not in out


def test_the_monitor_names_mavlink_enums():
    from edge.mavlink.monitor import describe

    line = describe({"type": "HEARTBEAT", "src": [1, 196], "fields": {"type": 18, "autopilot": 8, "system_status": 4}})
    assert line == "1:196 HEARTBEAT ONBOARD_CONTROLLER, INVALID, ACTIVE"
    line = describe({"type": "DISTANCE_SENSOR", "src": [1, 196], "fields": {"current_distance": 250, "orientation": 0}})
    assert line == "1:196 DISTANCE_SENSOR 2.50 m ROTATION_NONE"


def test_the_ground_station_says_when_the_edge_is_offline():
    from edge.groundstation.monitor import StreamStats, edge_state

    s = StreamStats()
    assert edge_state({"labels": s.summary(10.0)}, 1.0) is None  # just started
    assert edge_state({"labels": s.summary(10.0)}, 5.0) == "no publisher yet (5 s)"
    s.add(100.0, 1, 20.0)
    assert edge_state({"labels": s.summary(100.5)}, 60.0) is None
    assert edge_state({"labels": s.summary(103.0)}, 63.0) == "edge offline: no sample for 3 s"


@pytest.mark.slow
def test_subscribe_prints_no_publisher_while_nothing_arrives():
    p = arborseg("subscribe", "--connect", "tcp/127.0.0.1:9", "--duration", "3.5", "--interval", "1", timeout=60)
    assert p.returncode == 0, p.stderr
    assert "no publisher yet (2 s) (connecting to tcp/127.0.0.1:9)" in p.stdout or \
        "no publisher yet (3 s) (connecting to tcp/127.0.0.1:9)" in p.stdout, p.stdout
