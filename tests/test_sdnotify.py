import os
import socket
import subprocess
import time
from types import SimpleNamespace

import pytest

from edge.sdnotify import SystemdNotifier

from conftest import PY, ROOT

# its figures or timing windows hold only with nothing beside it: `make test` runs it alone
pytestmark = pytest.mark.alone


def listen(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(0.2)
    return s, path


def drain(sock, until):
    msgs = []
    while time.monotonic() < until:
        try:
            msgs.append(sock.recv(4096).decode())
        except socket.timeout:
            continue
    return msgs


def metrics(frames):
    return SimpleNamespace(frames_out=frames, stages={"out": SimpleNamespace(kind="sink", frames=frames)})


def test_watchdog_pings_only_while_frames_flow(tmp_path):
    sock, path = listen(tmp_path)
    n = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "30000"})
    n.on_tick(metrics(0))
    time.sleep(0.02)
    n.on_tick(metrics(1))
    time.sleep(0.02)
    n.on_tick(metrics(1))  # stalled: same count -> no ping
    time.sleep(0.02)
    n.on_tick(metrics(2))
    msgs = drain(sock, time.monotonic() + 0.3)
    kinds = [m.split("\n")[0] for m in msgs]
    assert kinds == ["READY=1", "WATCHDOG=1", "WATCHDOG=1"]


def test_no_socket_is_a_no_op():
    n = SystemdNotifier({})
    n.on_tick(metrics(5))
    assert not n.enabled and not n.ready


@pytest.mark.slow
def test_run_notifies_ready_watchdog_and_stopping(tmp_path):
    sock, path = listen(tmp_path)
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="200000")
    p = subprocess.Popen([PY, "-m", "edge.cli.main", "run", "--quiet", "--set", "graph.source=scene", "--set", "graph.stages=[]", "--set", "scene.fps=20",
                          "--set", "scene.frames=40", "--set", "scene.width=32", "--set", "scene.height=24",
                          "--set", 'graph.sinks=["null"]'], cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    msgs = drain(sock, time.monotonic() + 4.0)
    p.wait(30)
    assert p.returncode == 0, p.stderr.read()
    kinds = [m.split("\n")[0] for m in msgs]
    assert kinds[0] == "READY=1" and kinds.count("WATCHDOG=1") >= 2 and kinds[-1] == "STOPPING=1"
