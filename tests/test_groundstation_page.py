"""`arborseg subscribe --serve`: the live page in headless Chromium (Debian's chromium package).

Publisher (`arborseg run`, scene source, zenoh sink) and station are separate processes over
loopback with shared memory off; the browser is a third. The page records in data-
attributes how many distinct overlay images it has drawn (by a pixel checksum it computes
from a canvas), so the DOM Chromium dumps tells whether the frames on screen change.
"""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
import urllib.request

import pytest

from conftest import PY, ROOT
from zenoh_util import free_port

CHROMIUM = shutil.which("chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (make apt-test)")


def dump_dom(url: str, profile) -> str:
    # virtual time runs ahead while the page is idle and waits for its fetches, so 10 s of
    # virtual time is a few real seconds of polling
    p = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", "--virtual-time-budget=10000",
                        "--dump-dom", url], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout


def body_attrs(dom: str) -> dict[str, str]:
    m = re.search(r"<body([^>]*)>", dom)
    assert m, dom[:500]
    return dict(re.findall(r'data-([a-z-]+)="([^"]*)"', m.group(1)))


@pytest.mark.slow
def test_live_page_shows_overlay_frames_that_change(tmp_path):
    zport, hport = free_port(), free_port()
    cfg = tmp_path / "pub.toml"
    cfg.write_text(f"""
[graph]
source = "scene"
sinks = ["zenoh"]
[scene]
width = 64
height = 48
frames = 300
fps = 15
live = true
[zenoh]
listen = ["tcp/127.0.0.1:{zport}"]
labels_from = "gt"
overlay_hz = 10
""")
    station = subprocess.Popen([PY, "-m", "edge.cli.main", "subscribe", "--connect", f"tcp/127.0.0.1:{zport}",
                                "--serve", str(hport), "--duration", "40", "--json"], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pub = subprocess.Popen([PY, "-m", "edge.cli.main", "run", "--config", str(cfg), "--quiet"], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{hport}/"
    try:
        deadline = time.monotonic() + 20
        state = None
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(url + "state.json", timeout=2) as r:
                    state = json.load(r)
                if state["overlay_seq"] is not None:
                    break
            except OSError:
                pass
            time.sleep(0.2)
        assert state and state["overlay_seq"] is not None, "no overlay reached the station within 20 s"
        # A cold headless Chromium on a busy 2-core box can spend its virtual-time budget starting up;
        # give the first visit up to five tries to see the page draw.
        for attempt in range(5):
            first = dump_dom(url, tmp_path / f"profile1-{attempt}")
            if int(body_attrs(first).get("frames-shown", "0")) >= 2:
                break
        time.sleep(1.0)
        second = dump_dom(url, tmp_path / "profile2")
    finally:
        for p in (pub, station):
            p.terminate()
        for p in (pub, station):
            try:
                p.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()
    a, b = body_attrs(first), body_attrs(second)
    assert int(a["frames-shown"]) >= 2, f"the page drew only {a['frames-shown']} distinct overlay(s)"
    assert a["width"] == "64", "the drawn image is the 64x48 overlay"
    assert int(b["last-seq"]) > int(a["last-seq"]), "a later visit shows a later frame"
    assert a["last-sum"] != b["last-sum"]
    for name in ("ground", "sky", "trunk", "branch", "twig", "leaf"):
        assert re.search(rf"<td>{name}</td><td>\d+\.\d%</td>", second), f"class fraction of {name} shown"
    assert re.search(r'id="fps">\d+\.\d<', second), "labels fps shown"
