"""The live page of `arborseg subscribe --serve PORT`, on 127.0.0.1 only: the operator's screen.

Routes:
- / : the page (plain HTML and JavaScript, drawn on canvases; nothing to build);
- /state.json : every source heard (robot/camera), its online state, per-stream rate,
  capture-to-receive latency and drops, legend, the frame to show and its MAVLink picture;
- /view.img?src=ROBOT/CAMERA&kind=KIND&seq=N : one picture of that frame (KIND color,
  overlay, labels, depth, masked_depth; the X-Seq header says which frame it is);
- /overlay.jpg : the latest overlay JPEG of the first source, as received.

The page polls /state.json; when a source has a new frame it fetches its pictures, draws
them and records on the canvases what it drew (frame seq, a pixel checksum, the opacity,
sectors and legend entries) in data- attributes, so a headless browser can check it.
"""
from __future__ import annotations

import json
import math
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlsplit

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>ArborSeg ground station</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
* { box-sizing: border-box; }
body { font-family: sans-serif; background: #111; color: #eee; margin: 0; padding: 0.6em 1em; font-size: 14px; }
h1 { font-size: 1.25em; margin: 0 1em 0 0; display: inline-block; }
h2 { font-size: 1.1em; margin: 0.4em 0; }
header { display: flex; align-items: center; gap: 1em; flex-wrap: wrap; }
.badge { padding: 0.1em 0.6em; border-radius: 0.8em; font-weight: bold; font-size: 0.9em; }
[data-state="online"] > .badge, .badge[data-state="online"] { background: #1d6b2a; }
[data-state="offline"] > .badge, .badge[data-state="offline"] { background: #8c1d1d; }
[data-state="unknown"] > .badge, .badge[data-state="unknown"], .badge[data-state="waiting"] { background: #555; }
table { border-collapse: collapse; } td, th { padding: 0.1em 0.6em; text-align: left; }
th { color: #aaa; font-weight: normal; }
#sources tr[data-name] { cursor: pointer; } #sources tr.selected { background: #2a3340; }
#main { display: grid; grid-template-columns: minmax(0, 1fr) 340px; gap: 1em; }
aside { font-size: 12px; min-width: 0; } aside h2 { font-size: 13px; margin: 0.6em 0 0.2em; }
aside td, aside th { padding: 0.1em 0.35em; white-space: nowrap; }
#views { display: grid; grid-template-columns: repeat(2, minmax(0, 1fr)); gap: 0.5em; }
figure { margin: 0; background: #000; border: 1px solid #333; }
figcaption { padding: 0.2em 0.4em; color: #ccc; display: flex; gap: 0.6em; align-items: center; flex-wrap: wrap; }
/* two rows of views fit the window under the title lines; each keeps its aspect (letterboxed) */
canvas.view { display: block; width: 100%; height: auto; max-height: calc(50vh - 70px); object-fit: contain;
              image-rendering: pixelated; }
#tiles { display: grid; grid-template-columns: repeat(auto-fill, minmax(280px, 1fr)); gap: 0.5em; margin: 0.5em 0; }
#tiles figure { cursor: pointer; } #tiles canvas { max-height: 35vh; }
#legend { list-style: none; padding: 0; margin: 0.3em 0; columns: 2; }
#legend li { margin: 0.1em 0; } .swatch { display: inline-block; width: 1.1em; height: 1.1em; vertical-align: middle;
  margin-right: 0.4em; border: 1px solid #777; }
#polar { display: block; width: 260px; height: 260px; background: #0b0b0b; border: 1px solid #333; }
.bar { display: inline-block; height: 0.8em; background: #6a6; }
.muted { color: #999; } .ramp { height: 0.7em; width: 8em; display: inline-block;
  background: linear-gradient(to right, #7a0403, #f56918, #e1dd37, #61fc6c, #1bcfd4, #466be3, #30123b); }
</style></head>
<body data-frames-shown="0" data-last-seq="" data-last-sum="" data-sources="" data-selected="" data-mode="single">
<header>
  <h1>ArborSeg ground station</h1>
  <span class="badge" id="conn" data-state="unknown">station: connecting</span>
  <label><input type="checkbox" id="side"> side by side</label>
  <label><input type="checkbox" id="hold"> hold frame</label>
</header>
<section id="tiles" hidden></section>
<div id="main">
<section>
  <h2><span id="robot">-</span> <span class="badge" id="edge-state" data-state="unknown">waiting</span>
  <span class="muted" style="font-weight: normal; font-size: 13px">frame <span id="seq">-</span> &middot;
  <span id="fps">-</span> fps (labels) &middot; edge fps <span id="edgefps">-</span> &middot;
  model <span id="model">-</span></span></h2>
  <div id="views">
    <figure><canvas class="view" id="v-composite"></canvas><figcaption>color + labels
      <input type="range" id="opacity" min="0" max="100" value="50"> <span id="opacity-value">50%</span>
      <span class="muted" id="composite-note"></span></figcaption></figure>
    <figure><canvas class="view" id="v-labels"></canvas><figcaption>labels</figcaption></figure>
    <figure><canvas class="view" id="v-depth"></canvas><figcaption>depth <span class="ramp"></span>
      <span id="depth-span" class="muted"></span></figcaption></figure>
    <figure><canvas class="view" id="v-masked"></canvas><figcaption>masked depth (leaves removed,
      what mapping gets)</figcaption></figure>
  </div>
</section>
<aside>
  <h2>edges heard</h2>
  <table id="sources"><thead><tr><th>state</th><th>key expression</th><th>labels</th><th>latency</th>
  <th>drops</th></tr></thead><tbody></tbody></table>
  <h2>classes</h2><ul id="legend"></ul>
  <h2>MAVLink picture</h2>
  <canvas id="polar" width="260" height="260"></canvas>
  <p id="hint-text" class="muted">-</p>
  <h2>streams</h2>
  <table id="streams" title="latency: from capture on the edge to receipt here"><thead><tr><th>stream</th>
  <th>Hz</th><th>latency ms</th><th>recv</th><th>gaps</th><th>err</th></tr></thead><tbody></tbody></table>
  <p class="muted">latency: capture on the edge &rarr; received here, p50 / p99</p>
  <p id="drops" class="muted">-</p>
  <table id="fractions"></table>
</aside>
</div>
<script>
"use strict";
const $ = (id) => document.getElementById(id);
const frames = {};        // source name -> {seq, color, overlay, labels, depth, masked_depth} (bitmaps)
const loading = {};       // source name -> seq being fetched
const shownSums = new Set();
let sources = [], selected = null, side = false, hold = false, opacity = 0.5, lastState = null;
window.arborFrames = frames;

const params = new URLSearchParams(location.search);
if (params.get("src")) selected = params.get("src");
if (params.get("side") === "1") { side = true; $("side").checked = true; }
if (params.get("opacity")) { opacity = Math.min(1, Math.max(0, Number(params.get("opacity")) / 100) || 0);
  $("opacity").value = String(Math.round(opacity * 100)); $("opacity-value").textContent = $("opacity").value + "%"; }

function pixelSum(g, w, h) {
  const px = g.getImageData(0, 0, w, h).data;
  let sum = 0;
  for (let i = 0; i < px.length; i += 4) sum += px[i] + 3 * px[i + 1] + 7 * px[i + 2];
  return sum;
}
function fmt(v, d) { return v === null || v === undefined ? "-" : Number(v).toFixed(d); }
function ctx(cv, w, h) {
  if (cv.width !== w || cv.height !== h) { cv.width = w; cv.height = h; }
  return cv.getContext("2d", {willReadFrequently: true});
}
async function bitmap(name, kind, seq) {
  const url = "/view.img?src=" + encodeURIComponent(name) + "&kind=" + kind + "&seq=" + seq;
  const r = await fetch(url, {cache: "no-store"});
  if (!r.ok) return null;
  const bmp = await createImageBitmap(await r.blob(), {colorSpaceConversion: "none", premultiplyAlpha: "none"});
  return {seq: Number(r.headers.get("X-Seq")), bmp: bmp};
}

function drawComposite(cv, f) {
  const base = f.color || f.overlay;
  if (!base) return null;
  const w = base.bmp.width, h = base.bmp.height, g = ctx(cv, w, h);
  g.globalAlpha = 1; g.clearRect(0, 0, w, h); g.drawImage(base.bmp, 0, 0);
  const blended = Boolean(f.color && f.labels);
  if (blended) { g.globalAlpha = opacity; g.drawImage(f.labels.bmp, 0, 0); g.globalAlpha = 1; }
  const sum = pixelSum(g, w, h);
  Object.assign(cv.dataset, {seq: String(base.seq), sum: String(sum), opacity: String(opacity),
                             source: blended ? "color+labels" : (f.color ? "color" : "overlay")});
  return sum;
}
function drawPlain(cv, item) {
  if (!item) {  // this frame has no such picture: show none rather than another frame's
    const g = cv.getContext("2d"); g.fillStyle = "#000"; g.fillRect(0, 0, cv.width, cv.height);
    cv.dataset.seq = ""; return;
  }
  const w = item.bmp.width, h = item.bmp.height, g = ctx(cv, w, h);
  g.fillStyle = "#000"; g.fillRect(0, 0, w, h); g.drawImage(item.bmp, 0, 0);
  Object.assign(cv.dataset, {seq: String(item.seq), sum: String(pixelSum(g, w, h))});
}
function drawSelected() {
  const f = frames[selected];
  if (!f) return;
  const cv = $("v-composite"), sum = drawComposite(cv, f);
  $("composite-note").textContent = f.color ? "" : "(edge's own overlay: no color stream)";
  $("opacity").disabled = !f.color;
  if (sum !== null) {
    shownSums.add(String(f.seq) + ":" + sum);
    Object.assign(document.body.dataset, {framesShown: String(shownSums.size), lastSeq: String(f.seq),
                                          lastSum: String(sum), width: String(cv.width)});
  }
  drawPlain($("v-labels"), f.labels); drawPlain($("v-depth"), f.depth); drawPlain($("v-masked"), f.masked_depth);
}
function drawTiles() {
  if (!side) return;
  for (const s of sources) {
    const cv = document.querySelector('#tiles canvas[data-name="' + CSS.escape(s.name) + '"]');
    if (cv && frames[s.name]) drawComposite(cv, frames[s.name]);
  }
}

async function load(s) {
  const seq = s.view.seq;
  if (hold && frames[s.name]) return;  // the operator looks at this frame; statistics go on
  if (seq === null || loading[s.name] === seq || (frames[s.name] && frames[s.name].seq === seq)) return;
  loading[s.name] = seq;
  try {
    const kinds = s.view.have.filter((k) => ["color", "overlay", "labels", "depth", "masked_depth"].includes(k));
    const got = await Promise.all(kinds.map((k) => bitmap(s.name, k, seq)));
    // the MAVLink picture of this very frame, so that it stays with the views (and is held with them)
    const f = {seq: seq, hint: s.hint, hint_note: s.hint_note};
    kinds.forEach((k, i) => { if (got[i] && got[i].seq === seq) f[k] = got[i]; });
    if (hold && frames[s.name]) return;  // held while these were on their way
    frames[s.name] = f;
    if (s.name === selected) { drawSelected(); showHint(s); }
    if (side) drawTiles();
  } catch (e) { /* the station may be restarting: the next poll tries again */ }
  finally { if (loading[s.name] === seq) delete loading[s.name]; }
}

function drawPolar(hint) {
  const cv = $("polar"), g = cv.getContext("2d"), W = cv.width, c = W / 2, R = W / 2 - 22;
  g.clearRect(0, 0, W, W);
  g.strokeStyle = "#333"; g.fillStyle = "#888"; g.font = "11px sans-serif"; g.textAlign = "left";
  if (!hint) { Object.assign(cv.dataset, {sectors: "0", obstacles: "0", cm: "", seq: ""}); return; }
  const max = hint.max_distance_m;
  for (let k = 1; k <= 4; k++) {
    g.beginPath(); g.arc(c, c, R * k / 4, 0, 2 * Math.PI); g.stroke();
    g.fillText((max * k / 4).toFixed(1) + " m", c + R * k / 4 * 0.71 + 2, c + R * k / 4 * 0.71 + 10);
  }
  g.beginPath(); g.moveTo(c, c); g.lineTo(c, c - R - 8); g.stroke();
  g.textAlign = "center"; g.fillText("forward", c, 12);
  const rad = (deg) => (deg - 90) * Math.PI / 180;  // body angle: 0 forward (up), clockwise
  let drawn = 0, hits = 0;
  for (const s of hint.sectors) {
    const a0 = s.angle_deg - hint.increment_deg / 2, a1 = s.angle_deg + hint.increment_deg / 2;
    let r = R, fill = "rgba(150,150,150,0.18)";
    if (s.state === "clear") fill = "rgba(60,170,80,0.35)";
    if (s.state === "obstacle") {
      r = R * Math.min(1, s.distance_m / max); hits++;
      fill = "rgba(230," + Math.round(60 + 150 * Math.min(1, s.distance_m / max)) + ",40,0.9)";
    }
    g.beginPath(); g.moveTo(c, c); g.arc(c, c, Math.max(r, 2), rad(a0), rad(a1)); g.closePath();
    g.fillStyle = fill; g.fill(); drawn++;
  }
  Object.assign(cv.dataset, {sectors: String(drawn), obstacles: String(hits),
                             cm: hint.sectors.map((s) => s.cm).join(",")});
}

function renderSources(state) {
  const body = $("sources").tBodies[0];
  body.innerHTML = "";
  for (const s of sources) {
    const lab = s.streams.labels, tr = document.createElement("tr");
    tr.dataset.name = s.name; tr.dataset.state = s.state;
    if (s.name === selected) tr.className = "selected";
    const drops = s.drops.seq_gaps.labels + s.drops.station_queue + s.drops.bad_samples;
    tr.innerHTML = "<td class=badge></td><td></td><td>" + fmt(lab.rate_hz, 1) + " Hz</td><td>" +
      fmt(lab.latency_p50_ms, 0) + " ms</td><td>" + drops + "</td>";
    tr.cells[0].textContent = s.state; tr.cells[1].textContent = s.key;
    tr.onclick = () => { selected = s.name; render(lastState); };
    body.appendChild(tr);
  }
  document.body.dataset.sources = sources.map((s) => s.name).join(",");
}
function renderTiles() {
  const box = $("tiles");
  box.hidden = !side;
  document.body.dataset.mode = side ? "side" : "single";
  if (!side) return;
  const names = sources.map((s) => s.name).join(",");
  if (box.dataset.names !== names) {
    box.innerHTML = "";
    for (const s of sources) {
      const fig = document.createElement("figure"), cv = document.createElement("canvas");
      cv.className = "view"; cv.dataset.name = s.name;
      const cap = document.createElement("figcaption");
      cap.innerHTML = "<span class=badge></span><span></span>";
      fig.append(cv, cap); fig.onclick = () => { selected = s.name; render(lastState); };
      box.appendChild(fig);
    }
    box.dataset.names = names;
  }
  sources.forEach((s, i) => {
    const cap = box.children[i].querySelector("figcaption");
    cap.dataset.state = s.state;
    cap.children[0].textContent = s.state;
    cap.children[1].textContent = s.name + " \\u00b7 " + fmt(s.streams.labels.rate_hz, 1) + " Hz";
  });
}
function renderDetail(s) {
  $("robot").textContent = s.name;
  const badge = $("edge-state");
  badge.dataset.state = s.state;
  badge.textContent = s.state === "online" ? "online" : "offline" +
    (s.silent_s === null ? "" : " (" + fmt(s.silent_s, 1) + " s)");
  $("fps").textContent = fmt(s.streams.labels.rate_hz, 1);
  $("edgefps").textContent = s.edge_stats && s.edge_stats.fps !== null ? fmt(s.edge_stats.fps, 1) : "-";
  $("model").textContent = s.edge_stats ? (s.edge_stats.model || "?") : "-";
  $("seq").textContent = s.view.seq === null ? "-" : String(s.view.seq);
  const span = s.view.depth_span_mm;
  $("depth-span").textContent = span ? fmt(span[0] / 1000, 1) + " .. " + fmt(span[1] / 1000, 1) + " m" : "";
  const legend = $("legend"), names = s.legend.names, pal = s.legend.palette;
  if (legend.dataset.key !== JSON.stringify(s.legend)) {
    legend.innerHTML = "";
    names.forEach((name, i) => {
      const li = document.createElement("li"), sw = document.createElement("span");
      sw.className = "swatch"; sw.style.background = "rgb(" + pal[i].join(",") + ")";
      li.dataset.name = name; li.dataset.rgb = pal[i].join(",");
      li.append(sw, document.createTextNode(i + " " + name));
      legend.appendChild(li);
    });
    legend.dataset.key = JSON.stringify(s.legend);
    legend.dataset.entries = String(names.length);
  }
  const rows = [];
  for (const [name, st] of Object.entries(s.streams)) {
    if (!st.received && !st.errors) continue;
    rows.push("<tr data-stream='" + name + "' data-rate='" + fmt(st.rate_hz, 2) + "' data-latency='" +
      fmt(st.latency_p50_ms, 1) + "'><td>" + name + "</td><td>" + fmt(st.rate_hz, 1) + "</td><td>" +
      fmt(st.latency_p50_ms, 0) + " / " + fmt(st.latency_p99_ms, 0) + "</td><td>" + st.received + "</td><td>" +
      st.seq_gaps + "</td><td>" + st.errors + "</td></tr>");
  }
  $("streams").tBodies[0].innerHTML = rows.join("");
  const d = s.drops, e = d.edge || {};
  const edge = Object.entries(e).map(([k, v]) => k.replace(/_/g, " ") + " " + v).join(", ");
  $("drops").textContent = "drops: seq gaps labels " + d.seq_gaps.labels + ", masked depth " +
    d.seq_gaps.masked_depth + " \\u00b7 station queue " + d.station_queue + " \\u00b7 bad samples " +
    d.bad_samples + (edge ? " \\u00b7 edge: " + edge : "");
  $("drops").dataset.stationQueue = String(d.station_queue);
  const rowsF = Object.entries(s.class_fractions || {}).map(([k, v]) =>
    "<tr><td>" + k + "</td><td>" + (100 * v).toFixed(1) + "%</td><td><span class=bar style='width:" +
    Math.round(150 * v) + "px'></span></td></tr>");
  $("fractions").innerHTML = rowsF.join("");
  showHint(s);
}
// the MAVLink picture of the frame the views show: redrawn with them, not only at the next poll
function showHint(s) {
  const shown = frames[s.name] || {seq: s.view.seq, hint: s.hint, hint_note: s.hint_note};
  drawPolar(shown.hint);
  const polar = $("polar");
  polar.dataset.seq = shown.hint ? String(shown.seq) : "";
  const h = shown.hint, text = $("hint-text");
  if (!h) { text.textContent = shown.hint_note; text.dataset.leafFrac = ""; return; }
  const near = h.sectors.filter((x) => x.state === "obstacle").sort((a, b) => a.distance_m - b.distance_m)[0];
  text.textContent = "nearest wood " + (near ? fmt(near.distance_m, 2) + " m at " + fmt(near.angle_deg, 0) +
    "\\u00b0" : "none within " + h.max_distance_m + " m") + " \\u00b7 leaf fraction " +
    fmt(100 * h.leaf_frac, 1) + "% \\u00b7 wood " + fmt(100 * h.wood_frac, 1) + "% (" + h.sectors.length +
    " sectors, " + h.obstacles + "; " + shown.hint_note + ")";
  text.dataset.leafFrac = String(h.leaf_frac);
}
function render(state) {
  if (!state) return;
  sources = state.sources;
  if (sources.length && !sources.some((s) => s.name === selected)) selected = sources[0].name;
  document.body.dataset.selected = selected || "";
  renderSources(state); renderTiles();
  const s = sources.find((x) => x.name === selected);
  if (s) {
    renderDetail(s);
    if (frames[s.name] && frames[s.name].seq === s.view.seq) drawSelected();
  }
  for (const x of sources) if (side || x.name === selected) load(x);
  drawTiles();
}

$("opacity").addEventListener("input", () => {
  opacity = Number($("opacity").value) / 100;
  $("opacity-value").textContent = $("opacity").value + "%";
  drawSelected(); drawTiles();
});
$("side").addEventListener("change", () => { side = $("side").checked; render(lastState); });
$("hold").addEventListener("change", () => { hold = $("hold").checked; document.body.dataset.hold = hold ? "1" : "0"; });

async function poll() {
  try {
    const r = await fetch("/state.json", {cache: "no-store"});
    lastState = await r.json();
    $("conn").dataset.state = "online"; $("conn").textContent = "station: connected";
    render(lastState);
  } catch (e) {
    // the station is gone: nothing on this page is current any more
    $("conn").dataset.state = "offline"; $("conn").textContent = "station: unreachable";
    for (const tr of $("sources").tBodies[0].rows) tr.dataset.state = "unknown";
    $("edge-state").dataset.state = "unknown"; $("edge-state").textContent = "unknown";
  }
  setTimeout(poll, 150);
}
poll();
</script></body></html>
"""

VIEW_KINDS = ("color", "overlay", "labels", "depth", "masked_depth")


def finite(obj):
    """``obj`` with NaN and infinities as None: the browser's JSON.parse refuses them, and an
    edge's stats document may carry them."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return obj


class LivePage:
    """``station`` gives snapshot(), view_image(name, kind, seq) and latest_overlay()."""

    def __init__(self, port: int, station) -> None:
        self._station = station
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
        station = self._station

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, fmt, *args):  # quiet: the station prints its own status
                pass

            def _send(self, code: int, ctype: str, body: bytes, headers: dict | None = None) -> None:
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.end_headers()
                self.wfile.write(body)

            def _view(self, query: dict) -> None:
                name = query.get("src", [""])[0]
                kind = query.get("kind", [""])[0]
                try:
                    seq = int(query.get("seq", [""])[0])
                except ValueError:
                    seq = None
                if kind not in VIEW_KINDS:
                    self._send(400, "text/plain", f"kind: expected one of {', '.join(VIEW_KINDS)}\n".encode())
                    return
                got = station.view_image(name, kind, seq)
                if got is None:
                    self._send(404, "text/plain", b"no such picture received yet\n")
                    return
                seq, ctype, body = got
                self._send(200, ctype, body, {"X-Seq": str(seq)})

            def do_GET(self):  # noqa: N802 - http.server's name
                url = urlsplit(self.path)
                if url.path == "/":
                    self._send(200, "text/html; charset=utf-8", PAGE.encode())
                elif url.path == "/state.json":
                    self._send(200, "application/json", json.dumps(finite(station.snapshot())).encode())
                elif url.path == "/view.img":
                    self._view(parse_qs(url.query))
                elif url.path == "/overlay.jpg":
                    _, jpeg = station.latest_overlay()
                    if jpeg is None:
                        self._send(404, "text/plain", b"no overlay received yet\n")
                    else:
                        self._send(200, "image/jpeg", jpeg)
                else:
                    self._send(404, "text/plain", b"not found\n")

        return Handler
