"""The ground station's receiving side: subscribe, decode, keep the latest, optionally save.

Samples arrive on zenoh threads; the callback only copies the bytes into a small bounded
queue (the oldest is dropped when it is full, so a slow disk or decoder never backs up
zenoh), and one worker thread decodes. Every wait has a timeout.

One subscription may hear several publishers (``--robot '*'``): each robot/camera pair
is a Source with its own statistics, info document and last few decoded frames, kept by
seq so that the page shows labels, depth and color of one and the same frame.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..atomic import atomic_write
from ..zenoh import render, schema
from ..zenoh.session import SessionSettings, open_session
from . import views
from .monitor import OFFLINE_AFTER_S, StreamStats

log = logging.getLogger("arborseg.groundstation")


@dataclass
class Received:
    key: str
    payload: bytes
    attachment: bytes | None
    t_receive_ns: int


#: distinct robot/camera pairs one station keeps; samples of further ones are counted and dropped
MAX_SOURCES = 64
#: decoded frames kept per stream and source: enough to pair a preview with its labels
KEEP_FRAMES = {schema.LABELS: 8, schema.MASKED_DEPTH: 8, schema.COLOR: 3, schema.DEPTH: 3, schema.OVERLAY: 3}
#: longest wait between two info queries to a source that has not answered
INFO_RETRY_MAX_S = 10.0


def _new_streams() -> dict[str, StreamStats]:
    # stats come once a second: a rate over 2 s would read 0 or 1 Hz by the phase of the window
    return {s: StreamStats(every_frame=s in (schema.LABELS, schema.MASKED_DEPTH),
                           window_s=5.0 if s == schema.STATS else 2.0) for s in schema.STREAMS}


def _incomplete(info: dict | None) -> bool:
    """No info yet, or one sent before the edge's first frame (intrinsics null): ask again."""
    return info is None or (isinstance(info, dict) and "intrinsics" in info and info["intrinsics"] is None)


def _wildcard(chunk: str) -> bool:
    return "*" in chunk or "$" in chunk


@dataclass
class Source:
    """What the station knows of one publisher (robot/camera)."""

    robot: str
    camera: str
    streams: dict[str, StreamStats] = field(default_factory=_new_streams)
    info: dict | None = None
    stats_doc: dict | None = None
    fractions: dict[str, float] | None = None
    #: class table id of the last labels (attachment ``classes``)
    classes: str = "tree6/v1"
    #: stream -> seq -> decoded frame (labels/depth arrays) or payload (JPEG bytes), oldest first
    frames: dict[str, OrderedDict] = field(default_factory=lambda: {s: OrderedDict() for s in KEEP_FRAMES})
    #: samples of this source dropped from the full receive queue
    dropped: int = 0
    bad_samples: int = 0
    info_next_s: float = 0.0
    info_wait_s: float = 1.0
    # what was computed from which decoded arrays: a cache entry holds its inputs and is used only
    # while they are the very objects held (a seq can come again, after a restart)
    _hint: tuple | None = None
    _span: tuple | None = None
    _encoded: OrderedDict = field(default_factory=OrderedDict)

    @property
    def name(self) -> str:
        return f"{self.robot}/{self.camera}"

    def keep(self, stream: str, seq: int, value) -> None:
        ring = self.frames[stream]
        if ring and seq < max(ring) - KEEP_FRAMES[stream]:
            ring.clear()  # seq went far back: the publisher restarted
        ring[seq] = value
        ring.move_to_end(seq)
        while len(ring) > KEEP_FRAMES[stream]:
            ring.popitem(last=False)

    def view_seq(self) -> int | None:
        """The frame the page shows: the newest with labels and every picture stream this source
        sends; else the newest with labels and a color image (or overlay); else the newest labels."""
        labels = self.frames[schema.LABELS]
        sent = [k for k in (schema.MASKED_DEPTH, schema.COLOR, schema.DEPTH, schema.OVERLAY) if self.frames[k]]
        complete = [s for s in labels if all(s in self.frames[k] for k in sent)]
        if complete:
            return max(complete)
        for stream in (schema.COLOR, schema.OVERLAY):
            both = [s for s in self.frames[stream] if s in labels]
            if both:
                return max(both)
        return max(labels) if labels else None


class GroundStation:
    def __init__(self, settings: SessionSettings, robot: str = "robot1", camera: str = "cam0",
                 save_dir: str | None = None, queue_size: int = 16,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        #: seconds, for rates and the online state (tests pass their own)
        self.clock = clock
        self.robot, self.camera = robot, camera
        self.save_dir = Path(save_dir) if save_dir else None
        #: several publishers can match: their frames are saved under DIR/<robot>/<camera>/
        self.many = _wildcard(robot) or _wildcard(camera)
        self.sources: dict[str, Source] = {}
        #: samples of robot/camera pairs beyond MAX_SOURCES (counted and dropped)
        self.refused_sources = 0
        self._preset_info: dict | None = None
        self.saved = 0
        self.dropped = 0
        #: samples that could not be decoded (counted and dropped)
        self.bad_samples = 0
        #: why the decode thread stopped, when it did (the process then exits non-zero)
        self.failed: str | None = None
        self._q: queue.Queue[Received] = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._made_dirs: set[Path] = set()
        self.session = None
        self._sub = None

    # -- the source the one-camera views (CLI lines, the top of snapshot()) are about ----------
    def primary(self) -> Source | None:
        """The named robot/camera; with a wildcard subscription, the first source heard."""
        if not self.many:
            return self.sources.get(f"{self.robot}/{self.camera}")
        return next(iter(self.sources.values()), None)

    @property
    def streams(self) -> dict[str, StreamStats]:
        src = self.primary()
        return src.streams if src is not None else _new_streams()

    @property
    def info(self) -> dict | None:
        src = self.primary()
        return src.info if src is not None else self._preset_info

    @info.setter
    def info(self, doc: dict | None) -> None:
        """An info document for sources not heard yet: they start with it and are not queried."""
        self._preset_info = doc
        for src in self.sources.values():
            src.info = doc

    @property
    def fractions(self) -> dict[str, float] | None:
        src = self.primary()
        return None if src is None else src.fractions

    @property
    def stats_doc(self) -> dict | None:
        src = self.primary()
        return None if src is None else src.stats_doc

    def labels_received(self) -> int:
        with self._lock:
            return sum(s.streams[schema.LABELS].received for s in self.sources.values())

    def _source(self, robot: str, camera: str) -> Source | None:
        name = f"{robot}/{camera}"
        src = self.sources.get(name)
        if src is None:
            if len(self.sources) >= MAX_SOURCES:
                self.refused_sources += 1
                return None
            src = self.sources[name] = Source(robot, camera, info=self._preset_info)
        return src

    # -- lifecycle ------------------------------------------------------------------------
    def start(self, query_latest: bool = True) -> None:
        if self.save_dir is not None and not self.many:
            for d in ("labels", "overlay", "masked_depth"):
                (self.save_dir / d).mkdir(parents=True, exist_ok=True)
        self.session = open_session(self.settings)
        self._worker = threading.Thread(target=self._work, name="groundstation-decode", daemon=True)
        self._worker.start()
        self._sub = self.session.declare_subscriber(schema.key(self.robot, self.camera, "*"), self._on_sample)
        if query_latest:
            self.query_latest()

    def _take_info(self, reply_sample) -> None:
        where = str(reply_sample.key_expr)
        try:
            robot, camera, _ = schema.parse_key(where)
            doc = schema.decode_json(reply_sample.payload.to_bytes(), where)
        except schema.SchemaError as exc:
            log.warning("%s", exc)
            self.bad_samples += 1
            return
        with self._lock:
            src = self._source(robot, camera)
            if src is not None:
                src.info = doc

    def query_info(self, robot: str | None = None, camera: str | None = None, timeout_s: float = 1.0) -> dict | None:
        """Ask for the info document (intrinsics, classes, palette) of the publisher(s)."""
        if self.session is None:
            return self.info
        for reply in self.session.get(schema.key(robot or self.robot, camera or self.camera, schema.INFO),
                                      timeout=timeout_s):
            if reply.ok is not None:
                self._take_info(reply.ok)
        return self.info

    def query_latest(self, timeout_s: float = 2.0) -> int:
        """Ask the publishers for info and the latest sample of each stream (a late joiner's catch-up)."""
        n = 0
        for reply in self.session.get(schema.key(self.robot, self.camera, "*"), timeout=timeout_s):
            if reply.ok is None:
                continue
            s = reply.ok
            if schema.stream_of(s.key_expr) == schema.INFO:
                self._take_info(s)
                continue
            self._on_sample(s)
            n += 1
        return n

    def stop(self) -> None:
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=5.0)
        session, self.session = self.session, None
        if session is not None:
            if self._sub is not None:
                self._sub.undeclare()
            session.close()

    # -- receiving ------------------------------------------------------------------------
    def _on_sample(self, sample) -> None:
        att = sample.attachment
        item = Received(str(sample.key_expr), sample.payload.to_bytes(), None if att is None else att.to_bytes(),
                        time.time_ns())
        while True:
            try:
                self._q.put_nowait(item)
                return
            except queue.Full:
                try:
                    old = self._q.get_nowait()
                    self.dropped += 1
                    self._count_drop(old.key)
                except queue.Empty:
                    pass

    def _count_drop(self, key: str) -> None:
        parts = key.split("/")
        src = self.sources.get("/".join(parts[1:3])) if len(parts) == 4 else None
        if src is not None:
            src.dropped += 1

    def _work(self) -> None:
        try:
            self._decode_loop()
        except BaseException as exc:  # noqa: BLE001 - reported; the process must not go on deaf
            self.failed = f"the decode thread died: {type(exc).__name__}: {exc}"
            log.error("%s", self.failed)

    def _decode_loop(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                src = self.handle(item)
                now = time.monotonic()
                if src is not None and _incomplete(src.info) and now >= src.info_next_s:
                    # a publisher appeared after we started: discover what it is, backing off
                    # so that one without a queryable does not stall the decoding
                    src.info_next_s = now + src.info_wait_s
                    src.info_wait_s = min(2 * src.info_wait_s, INFO_RETRY_MAX_S)
                    self.query_info(src.robot, src.camera)
            except Exception as exc:  # noqa: BLE001 - any sample may be hostile: counted, dropped
                self._count_bad(item.key)
                if isinstance(exc, schema.SchemaError):
                    log.warning("%s", exc)
                else:
                    log.warning("%s: bad sample dropped (%s: %s)", item.key[:200], type(exc).__name__, exc)

    def _count_bad(self, key: str) -> None:
        with self._lock:
            self.bad_samples += 1
            parts = key.split("/")
            src = self.sources.get("/".join(parts[1:3])) if len(parts) == 4 else None
            if src is not None:
                src.bad_samples += 1
                st = src.streams.get(parts[3])
                if st is not None:
                    st.errors += 1

    def handle(self, item: Received) -> Source | None:
        """Decode one sample into its source's state; raises on a sample that breaks the schema."""
        robot, camera, stream = schema.parse_key(item.key)
        if stream not in schema.STREAMS:
            return None  # a stream of a later schema minor: not ours to show
        att = schema.Attachment.from_bytes(item.attachment, item.key)
        shape = (att.height, att.width)
        with self._lock:
            src = self._source(robot, camera)
        if src is None:
            return None
        base = f"{att.seq:06d}"
        if stream == schema.LABELS:
            labels = schema.decode_labels(item.payload, item.key, shape)
            table = views.table_of(att.classes)
            fractions = render.class_fractions(labels, table)
            with self._lock:
                src.fractions, src.classes = fractions, att.classes
                src.keep(stream, att.seq, labels)
            self._save(src, "labels", base + ".png", item.payload)
        elif stream in (schema.MASKED_DEPTH, schema.DEPTH):
            depth = schema.decode_depth_mm(item.payload, item.key, shape)
            with self._lock:
                src.keep(stream, att.seq, depth)
            if stream == schema.MASKED_DEPTH:
                self._save(src, "masked_depth", base + ".png", item.payload)
        elif stream in (schema.OVERLAY, schema.COLOR):
            rgb = schema.decode_jpeg(item.payload, item.key)
            if rgb.shape[:2] != shape:
                raise schema.SchemaError(f"{item.key}: image is {rgb.shape[0]}x{rgb.shape[1]} (HxW), the "
                                         f"attachment says {shape[0]}x{shape[1]}")
            with self._lock:
                src.keep(stream, att.seq, item.payload)
            if stream == schema.OVERLAY and self.save_dir is not None:
                self._save(src, "overlay", base + ".png", schema.encode_png_rgb(rgb))
        elif stream == schema.STATS:
            doc = schema.decode_json(item.payload, item.key)
            with self._lock:
                src.stats_doc = doc
        latency_ms = (item.t_receive_ns - att.t_capture_ns) / 1e6
        with self._lock:
            src.streams[stream].add(self.clock(), att.seq, latency_ms)
        return src

    def _save(self, src: Source, sub: str, name: str, data: bytes) -> None:
        if self.save_dir is None:
            return
        folder = (self.save_dir / src.robot / src.camera if self.many else self.save_dir) / sub
        if folder not in self._made_dirs:
            folder.mkdir(parents=True, exist_ok=True)
            self._made_dirs.add(folder)
        path = folder / name
        k = 1
        while path.exists():
            # an edge that restarted counts seq from 0 again: keep what an earlier frame wrote
            path = folder / f"{Path(name).stem}-{k}{Path(name).suffix}"
            k += 1
        atomic_write(path, data)  # a reader never sees half a file
        self.saved += 1

    # -- views ----------------------------------------------------------------------------
    def _source_view(self, src: Source, now: float) -> dict:
        """One source as the page sees it; the caller holds the lock."""
        streams = {k: v.summary(now) for k, v in src.streams.items()}
        silent = [s["silent_s"] for s in streams.values() if s["silent_s"] is not None]
        seq = src.view_seq()
        names, palette = views.palette_of(src.info, src.classes)
        have = [k for k, ring in src.frames.items() if seq is not None and seq in ring]
        labels = src.frames[schema.LABELS].get(seq)
        edge_drops = (src.stats_doc or {}).get("drops")
        return {
            "name": src.name, "robot": src.robot, "camera": src.camera,
            "key": schema.key(src.robot, src.camera, "*"),
            "state": "online" if silent and min(silent) < OFFLINE_AFTER_S else "offline",
            "silent_s": min(silent) if silent else None,
            "streams": streams,
            "class_fractions": src.fractions,
            "edge_stats": src.stats_doc,
            "info": src.info,
            "legend": {"names": names, "palette": palette},
            "view": {"seq": seq, "have": have,
                     "width": None if labels is None else int(labels.shape[1]),
                     "height": None if labels is None else int(labels.shape[0])},
            "drops": {"seq_gaps": {k: streams[k]["seq_gaps"] for k in (schema.LABELS, schema.MASKED_DEPTH)},
                      "station_queue": src.dropped, "bad_samples": src.bad_samples,
                      "edge": edge_drops if isinstance(edge_drops, dict) else None},
            "overlay_seq": max(src.frames[schema.OVERLAY]) if src.frames[schema.OVERLAY] else None,
        }

    def _hint_inputs(self, src: Source, seq: int | None):
        labels = src.frames[schema.LABELS].get(seq)
        for stream in (schema.DEPTH, schema.MASKED_DEPTH):
            depth = src.frames[stream].get(seq)
            if labels is not None and depth is not None:
                return labels, depth, stream
        return labels, None, None

    def hint(self, src: Source, seq: int | None) -> tuple[dict | None, str]:
        """The MAVLink picture of frame ``seq`` of ``src`` and a note on what it rests on."""
        with self._lock:
            cached = src._hint
            labels, depth, stream = self._hint_inputs(src, seq)
            info, classes = src.info, src.classes
        if depth is None:
            return None, "waiting for labels and depth of one frame"
        if cached is not None and cached[0] is labels and cached[1] is depth:
            return cached[2], cached[3]
        if depth.shape != labels.shape:  # each sample matched its own attachment, not one another
            return None, f"labels and {stream} of frame {seq} differ in size"
        intr = views.intrinsics_of(info, labels.shape)
        if intr is None:
            return None, "waiting for the edge's intrinsics (info)"
        hint = views.mavlink_hint(labels, depth, intr, classes)
        note = ("from depth and labels" if stream == schema.DEPTH else
                "from masked depth: a sector that holds only leaves reads unknown")
        with self._lock:
            src._hint = (labels, depth, hint, note)
        return hint, note

    def depth_span(self, src: Source, seq: int | None) -> tuple[int, int] | None:
        """The depth span (mm) that both depth views of frame ``seq`` stretch their ramp over:
        that of the full depth when it is there, so the two views share one scale."""
        with self._lock:
            depth = src.frames[schema.DEPTH].get(seq)
            if depth is None:
                depth = src.frames[schema.MASKED_DEPTH].get(seq)
            if src._span is not None and src._span[0] is depth:
                return src._span[1]
        span = None if depth is None else views.depth_range_mm(depth)
        with self._lock:
            src._span = (depth, span)
        return span

    def snapshot(self) -> dict:
        now = self.clock()
        with self._lock:
            sources = {name: self._source_view(src, now) for name, src in sorted(self.sources.items())}
            objs = list(self.sources.values())
        for src in objs:
            view = sources[src.name]
            hint, note = self.hint(src, view["view"]["seq"])
            view["hint"], view["hint_note"] = hint, note
            span = self.depth_span(src, view["view"]["seq"])
            view["view"]["depth_span_mm"] = None if span is None else list(span)
        prim = self.primary()
        top = sources.get(prim.name) if prim is not None else None
        return {
            "robot": self.robot, "camera": self.camera,
            "streams": top["streams"] if top else {k: v.summary(now) for k, v in _new_streams().items()},
            "class_fractions": top["class_fractions"] if top else None,
            "overlay_seq": top["overlay_seq"] if top else None,
            "edge_stats": top["edge_stats"] if top else None,
            "info": top["info"] if top else self._preset_info,
            "saved": self.saved,
            "dropped_in_queue": self.dropped,
            "bad_samples": self.bad_samples,
            "refused_sources": self.refused_sources,
            "offline_after_s": OFFLINE_AFTER_S,
            "sources": list(sources.values()),
        }

    def latest_overlay(self) -> tuple[int | None, bytes | None]:
        with self._lock:
            src = self.primary()
            ring = None if src is None else src.frames[schema.OVERLAY]
            if not ring:
                return None, None
            seq = max(ring)
            return seq, ring[seq]

    def view_image(self, name: str, kind: str, seq: int | None) -> tuple[int, str, bytes] | None:
        """(seq, content type, bytes) of one picture of a source: ``color`` / ``overlay`` (JPEG as
        received), ``labels`` (palette colours, void transparent), ``depth`` / ``masked_depth``
        (colour ramp over the frame's depth span). Frame ``seq`` if it is still held, else the newest."""
        with self._lock:
            src = self.sources.get(name)
            if src is None or kind not in KEEP_FRAMES:
                return None
            ring = src.frames[kind]
            if not ring:
                return None
            if seq not in ring:
                seq = max(ring)
            value = ring[seq]
            palette = views.palette_of(src.info, src.classes)[1]
            entry = src._encoded.get((kind, seq))
            cached = entry[1] if entry is not None and entry[0] is value and entry[2] == palette else None
        if kind in (schema.COLOR, schema.OVERLAY):
            return seq, "image/jpeg", value
        if cached is None:
            if kind == schema.LABELS:
                cached = views.encode_png_rgba(views.labels_rgba(value, palette))
            else:
                cached = views.encode_png_rgb(views.depth_rgb(value, self.depth_span(src, seq)))
            with self._lock:
                src._encoded[(kind, seq)] = (value, cached, palette)
                while len(src._encoded) > 12:
                    src._encoded.popitem(last=False)
        return seq, "image/png", cached
