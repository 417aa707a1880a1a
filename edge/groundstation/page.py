"""The live page of `arborseg subscribe --serve PORT`, on 127.0.0.1 only.

Routes: / (the page), /state.json (rates, fps, class fractions, overlay seq),
/overlay.jpg (the latest overlay JPEG as received). The page polls /state.json and
reloads the image when a new overlay arrived; after each image it records what it showed
(seq and a pixel checksum) in data- attributes, so a headless browser can tell that the
frames on screen change.
"""
from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>ArborSeg ground station</title>
<style>
body { font-family: sans-serif; background: #111; color: #eee; margin: 1em; }
#overlay { max-width: 100%; image-rendering: pixelated; border: 1px solid #444; }
table { border-collapse: collapse; } td { padding: 0 0.6em; }
.bar { display: inline-block; height: 0.8em; background: #6a6; }
</style></head>
<body data-frames-shown="0" data-last-seq="" data-last-sum="">
<h1>ArborSeg <span id="robot"></span></h1>
<p>overlay seq <span id="seq">-</span> &middot; <span id="fps">-</span> fps (labels) &middot;
edge fps <span id="edgefps">-</span></p>
<img id="overlay" alt="waiting for the first overlay">
<canvas id="probe" style="display:none"></canvas>
<table id="fractions"></table>
<script>
const shown = new Set();
let wanted = null;
const img = document.getElementById("overlay");
img.onload = () => {
  const c = document.getElementById("probe");
  c.width = img.naturalWidth; c.height = img.naturalHeight;
  const g = c.getContext("2d");
  g.drawImage(img, 0, 0);
  const px = g.getImageData(0, 0, c.width, c.height).data;
  let sum = 0;
  for (let i = 0; i < px.length; i += 4) sum += px[i] + 3 * px[i + 1] + 7 * px[i + 2];
  shown.add(sum);
  document.body.dataset.framesShown = String(shown.size);
  document.body.dataset.lastSeq = img.dataset.seq;
  document.body.dataset.lastSum = String(sum);
  document.body.dataset.width = String(img.naturalWidth);
};
async function poll() {
  try {
    const s = await (await fetch("/state.json", {cache: "no-store"})).json();
    document.getElementById("robot").textContent = s.robot + "/" + s.camera;
    const lab = s.streams.labels;
    document.getElementById("fps").textContent = lab.rate_hz.toFixed(1);
    if (s.edge_stats) document.getElementById("edgefps").textContent = s.edge_stats.fps.toFixed(1);
    if (s.overlay_seq !== null && s.overlay_seq !== wanted) {
      wanted = s.overlay_seq;
      img.dataset.seq = String(wanted);
      img.src = "/overlay.jpg?seq=" + wanted;
      document.getElementById("seq").textContent = wanted;
    }
    const rows = Object.entries(s.class_fractions || {}).map(([k, v]) =>
      "<tr><td>" + k + "</td><td>" + (100 * v).toFixed(1) + "%</td><td><span class=bar style='width:" +
      Math.round(200 * v) + "px'></span></td></tr>");
    document.getElementById("fractions").innerHTML = rows.join("");
  } catch (e) { /* the station may be restarting; try again */ }
  setTimeout(poll, 150);
}
poll();
</script></body></html>
"""


class LivePage:
    def __init__(self, port: int, snapshot: Callable[[], dict], overlay: Callable[[], tuple]) -> None:
        self._snapshot, self._overlay = snapshot, overlay
        handler = self._make_handler()
        self.server = ThreadingHTTPServer(("127.0.0.1", port), handler)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self._thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="groundstation-page", daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(timeout=5.0)

    def _make_handler(self):
        page = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, fmt, *args):  # quiet: the station prints its own status
                pass

            def _send(self, code: int, ctype: str, body: bytes) -> None:
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self):  # noqa: N802 - http.server's name
                path = self.path.split("?", 1)[0]
                if path == "/":
                    self._send(200, "text/html; charset=utf-8", PAGE.encode())
                elif path == "/state.json":
                    self._send(200, "application/json", json.dumps(page._snapshot()).encode())
                elif path == "/overlay.jpg":
                    _, jpeg = page._overlay()
                    if jpeg is None:
                        self._send(404, "text/plain", b"no overlay received yet\n")
                    else:
                        self._send(200, "image/jpeg", jpeg)
                else:
                    self._send(404, "text/plain", b"not found\n")

        return Handler
