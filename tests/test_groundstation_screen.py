"""The operator's page of `arborseg subscribe --serve`, driven in headless Chromium.

Two publishers (`arborseg run`, scene source, zenoh sink; robot1 and robot2) and one station
(`--robot '*'`) are separate processes over loopback, multicast scouting and shared memory
off; Chromium is driven over the DevTools pipe, and every check reads what the page drew:
canvas pixels, the data- attributes it records, computed colours.
"""
from __future__ import annotations

import json
import shutil
import signal
import subprocess
import time
import urllib.request

import numpy as np
import pytest

from cdp_pipe import Chromium
from conftest import PY, ROOT
from zenoh_util import free_port

CHROMIUM = shutil.which("chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]
FRAMES = 600  # the scene's orbit depends on its length: publisher and test use the same

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (make apt-test)")


def publisher(tmp_path, robot: str, port: int) -> subprocess.Popen:
    cfg = tmp_path / f"{robot}.toml"
    cfg.write_text(f"""
[graph]
source = "scene"
stages = []
sinks = ["zenoh"]
[scene]
width = 64
height = 48
frames = {FRAMES}
fps = 15
live = true
[zenoh]
robot = "{robot}"
listen = ["tcp/127.0.0.1:{port}"]
labels_from = "gt"
overlay_hz = 10
""")
    return subprocess.Popen([PY, "-m", "edge.cli.main", "run", "--config", str(cfg), "--quiet"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def state(url: str) -> dict | None:
    try:
        with urllib.request.urlopen(url + "state.json", timeout=2) as r:
            return json.load(r)
    except OSError:
        return None


def scene_frame(seq: int):
    from edge.stage import StageContext
    from edge.stages.scene import AnalyticSceneSource, SceneConfig

    src = AnalyticSceneSource(SceneConfig(width=64, height=48, frames=FRAMES))
    src.open(StageContext("scene"))
    for _ in range(seq):
        src.read()
    return src.read()


def expected_sectors_cm(seq: int) -> list[int]:
    """What the mavlink sink sends for frame ``seq`` of the scene (its default settings)."""
    from edge.stages.mavlink_sink import MavlinkConfig, MavlinkSink

    class Ctx:
        def count(self, key, n=1):
            pass

    sink = MavlinkSink(MavlinkConfig())
    sink.ctx = Ctx()
    return sink.obstacle_message(scene_frame(seq)).distances[:24]


# the pixels of a canvas, and of a bitmap the page holds drawn alone, as flat RGBA arrays
PIXELS_JS = """(() => { const c = document.getElementById(%r);
  return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data); })()"""
BITMAP_JS = """(() => { const f = window.arborFrames[document.body.dataset.selected], b = f[%r].bmp;
  const c = document.createElement('canvas'); c.width = b.width; c.height = b.height;
  const g = c.getContext('2d'); g.drawImage(b, 0, 0);
  return Array.from(g.getImageData(0, 0, b.width, b.height).data); })()"""


def set_opacity(browser: Chromium, percent: int) -> np.ndarray:
    """Move the slider as a user would (value + input event); the composite drawn for it."""
    browser.js(f"(() => {{ const s = document.getElementById('opacity'); s.value = '{percent}';"
               "s.dispatchEvent(new Event('input')); })()")
    assert float(browser.js("document.getElementById('v-composite').dataset.opacity")) == percent / 100
    return np.array(browser.js(PIXELS_JS % "v-composite"), np.int32).reshape(-1, 4)


@pytest.mark.slow
def test_operator_page_draws_views_legend_hint_and_sees_an_edge_go_offline(tmp_path):
    from edge.classes import SIX

    p1, p2, hport = free_port(), free_port(), free_port()
    station = subprocess.Popen([PY, "-m", "edge.cli.main", "subscribe", "--connect", f"tcp/127.0.0.1:{p1}",
                                "--connect", f"tcp/127.0.0.1:{p2}", "--robot", "*", "--camera", "*",
                                "--serve", str(hport), "--duration", "60", "--json"], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pubs = {"robot1": publisher(tmp_path, "robot1", p1), "robot2": publisher(tmp_path, "robot2", p2)}
    url = f"http://127.0.0.1:{hport}/"
    browser = None
    try:
        deadline = time.monotonic() + 30
        snap = None
        while time.monotonic() < deadline:
            snap = state(url)
            if snap and len(snap["sources"]) == 2 and all(s["hint"] and s["view"]["seq"] is not None
                                                          for s in snap["sources"]):
                break
            time.sleep(0.2)
        assert snap and len(snap["sources"]) == 2, f"the station did not hear both publishers: {snap}"
        assert sorted(s["key"] for s in snap["sources"]) == ["arborseg/robot1/cam0/*", "arborseg/robot2/cam0/*"]

        browser = Chromium(CHROMIUM, FLAGS, tmp_path / "profile")
        browser.goto(url + "?src=robot1/cam0")
        browser.wait_for("document.body.dataset.sources.split(',').length === 2 && "
                         "document.getElementById('v-composite').dataset.source === 'color+labels' && "
                         "document.getElementById('v-depth').dataset.seq && "
                         "document.getElementById('polar').dataset.sectors === '24'")

        # the legend: every class of the table, in the palette's colours
        legend = browser.js("Array.from(document.querySelectorAll('#legend li')).map(li => "
                            "[li.dataset.name, getComputedStyle(li.querySelector('.swatch')).backgroundColor])")
        assert legend == [[n, "rgb({}, {}, {})".format(*c)] for n, c in zip(SIX.names, SIX.palette)]

        # the label view holds palette colours only (void black), of at least three classes
        labels_px = np.array(browser.js(PIXELS_JS % "v-labels"), np.int32).reshape(-1, 4)[:, :3]
        colours = {tuple(c) for c in np.unique(labels_px, axis=0)}
        assert colours <= set(SIX.palette) | {(0, 0, 0)} and len(colours & set(SIX.palette)) >= 3

        # the opacity slider: 0 shows the color image, 100 the label colours, 50 half of each
        # (on one frame: 'hold frame' stops the page from loading newer ones)
        browser.js("document.getElementById('hold').click()")
        assert browser.js("document.body.dataset.hold") == "1"
        color = np.array(browser.js(BITMAP_JS % "color"), np.int32).reshape(-1, 4)
        labels = np.array(browser.js(BITMAP_JS % "labels"), np.int32).reshape(-1, 4)
        at0, at100, at50 = set_opacity(browser, 0), set_opacity(browser, 100), set_opacity(browser, 50)
        solid = labels[:, 3] == 255
        assert solid.mean() > 0.5
        assert np.abs(at0[:, :3] - color[:, :3]).max() <= 1
        assert np.abs(at100[solid, :3] - labels[solid, :3]).max() <= 1
        assert np.abs(at50[solid, :3] - (color[solid, :3] + labels[solid, :3]) / 2).max() <= 1.5
        assert np.abs(at0 - at100).sum() > 0
        browser.js("document.getElementById('hold').click()")

        # views are scaled to the window, keeping their aspect
        rect = browser.js("(() => { const r = document.getElementById('v-composite').getBoundingClientRect();"
                          "return [r.width, r.height]; })()")
        assert rect[0] >= 4 * 64 and abs(rect[1] / rect[0] - 48 / 64) < 0.02

        # the MAVLink picture: 24 sectors, the distances the mavlink sink sends for that frame
        # (read at once: the page redraws it as frames come)
        seq, cm, obstacles, views_seq = browser.js(
            "(() => { const p = document.getElementById('polar').dataset;"
            "return [p.seq, p.cm, p.obstacles, document.getElementById('v-labels').dataset.seq]; })()")
        assert seq == views_seq, "the polar plot is of the frame the views show"
        drawn_cm = [int(v) for v in cm.split(",")]
        want = expected_sectors_cm(int(seq))
        assert len(drawn_cm) == 24 and any(v <= 1000 for v in want), want
        assert max(abs(a - b) for a, b in zip(drawn_cm, want)) <= 1, (seq, drawn_cm, want)
        assert obstacles == str(sum(v <= 1000 for v in want))
        assert browser.js("document.getElementById('hint-text').dataset.leafFrac") not in ("", None)

        # per-stream rate and latency of the labels
        rate, latency = browser.js("(() => { const r = document.querySelector('#streams tr[data-stream=labels]');"
                                   "return [Number(r.dataset.rate), Number(r.dataset.latency)]; })()")
        assert rate > 1 and 0 < latency < 1000  # paced at 15 fps: a loaded host publishes fewer, or in bursts

        # both edges side by side, each drawn
        browser.js("document.getElementById('side').click()")
        browser.wait_for("document.querySelectorAll('#tiles canvas[data-seq]').length === 2", timeout=10)
        assert browser.js("document.body.dataset.mode") == "side"

        # an edge that dies shows offline within 2 s; the other stays online
        row = "document.querySelector('#sources tr[data-name=\"%s\"]').dataset.state"
        assert browser.js(row % "robot2/cam0") == "online"
        pubs["robot2"].send_signal(signal.SIGKILL)
        t0 = time.monotonic()
        browser.wait_for(f"{row % 'robot2/cam0'} === 'offline'", timeout=5, period=0.05)
        took = time.monotonic() - t0
        print(f"robot2 shown offline {took:.2f} s after its publisher was killed")
        assert took < 2.0, f"offline shown {took:.2f} s after the edge died"
        assert browser.js(row % "robot1/cam0") == "online"
    finally:
        if browser is not None:
            browser.close()
        for p in (*pubs.values(), station):
            if p.poll() is None:
                p.terminate()
        outputs = {}
        for p in (*pubs.values(), station):
            try:
                outputs[p] = p.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                outputs[p] = p.communicate()
    # the station's status lines come per edge, and its summary lists both
    out, err = outputs[station]
    assert "-- arborseg/robot1/cam0/* (online)" in err, err[-2000:]
    assert [s["name"] for s in json.loads(out.strip().splitlines()[-1])["sources"]] == ["robot1/cam0", "robot2/cam0"]
