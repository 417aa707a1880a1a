"""Shared by the zenoh tests: free ports, the helper processes, expected scene frames."""
from __future__ import annotations

import hashlib
import json
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
HELPER = ROOT / "tests" / "zenoh_publish_helper.py"
PLAIN = ROOT / "tests" / "zenoh_plain_client.py"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_publisher(listen: str, frames: int, *, fps: float = 20.0, wait_subscriber: float = 0.0,
                    hold: float = 0.0, zenoh_config: str = "", size: str = "64x48") -> subprocess.Popen:
    args = [PY, str(HELPER), "--listen", listen, "--frames", str(frames), "--fps", str(fps), "--size", size,
            "--wait-subscriber", str(wait_subscriber), "--hold", str(hold)]
    if zenoh_config:
        args += ["--zenoh-config", zenoh_config]
    return subprocess.Popen(args, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def read_json_line(proc: subprocess.Popen, timeout: float = 20.0) -> dict:
    """The next JSON line of a helper's stdout, waiting at most ``timeout`` seconds."""
    import select
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        r, _, _ = select.select([proc.stdout], [], [], 0.1)
        if r:
            line = proc.stdout.readline()
            if not line:
                break
            if line.startswith("{"):
                return json.loads(line)
    proc.kill()
    raise AssertionError(f"helper printed no JSON line within {timeout}s; stderr:\n{proc.stderr.read()}")


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> tuple[str, str]:
    try:
        out, err = proc.communicate(input="" if proc.stdin and not proc.stdin.closed else None, timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate(timeout=5)
    return out, err


def receiving_labels(line: str) -> bool:
    """A status line of `arborseg subscribe` (on stderr with --json) that shows labels arriving."""
    m = re.match(r"labels\s.*\breceived (\d+)", line)
    return m is not None and int(m.group(1)) > 0


def first_seq(stream: dict) -> int:
    """The seq of the first sample a subscriber got on a stream sent every frame, from its snapshot
    (or a little less: the cached sample a late joiner is sent may arrive after newer ones)."""
    return stream["last_seq"] - (stream["received"] - 1) - stream["seq_gaps"]


def scene_frames(n: int, width: int = 64, height: int = 48):
    """The frames the helper and a default scene source publish: the source is deterministic."""
    from edge.stage import StageContext
    from edge.stages.scene import AnalyticSceneSource, SceneConfig

    src = AnalyticSceneSource(SceneConfig(width=width, height=height, frames=n))
    src.open(StageContext("scene"))
    return [src.read() for _ in range(n)]


def sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()
