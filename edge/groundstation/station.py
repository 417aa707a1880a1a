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
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..zenoh import schema
from ..zenoh.session import SessionSettings, open_session
from .decode import decode_into
from .monitor import OFFLINE_AFTER_S, StreamStats
from .saving import FrameSaver
from .snapshot import FrameViews, source_view
from .source import Source, new_streams

log = logging.getLogger("arborseg.groundstation")


@dataclass
class Received:
    key: str
    payload: bytes
    attachment: bytes | None
    t_receive_ns: int


#: distinct robot/camera pairs one station keeps; samples of further ones are counted and dropped
MAX_SOURCES = 64
#: longest wait between two info queries to a source that has not answered
INFO_RETRY_MAX_S = 10.0


class DropOldestQueue(queue.Queue):
    """A bounded queue whose producer never waits: when full, the oldest item makes room."""

    def put_dropping(self, item, on_drop: Callable[[object], None]) -> None:
        while True:
            try:
                self.put_nowait(item)
                return
            except queue.Full:
                try:
                    on_drop(self.get_nowait())
                except queue.Empty:
                    pass


def _key_parts(sources: dict[str, Source], key: str) -> tuple[Source | None, list[str]]:
    """The source a sample key names, if it is held, and the key's parts."""
    parts = key.split("/")
    return (sources.get("/".join(parts[1:3])) if len(parts) == 4 else None), parts


def _wildcard(chunk: str) -> bool:
    return "*" in chunk or "$" in chunk


class GroundStation:
    def __init__(self, settings: SessionSettings, robot: str = "robot1", camera: str = "cam0",
                 save_dir: str | None = None, queue_size: int = 16,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        #: seconds, for rates and the online state (tests pass their own)
        self.clock = clock
        self.robot, self.camera = robot, camera
        #: several publishers can match: their frames are saved under DIR/<robot>/<camera>/
        self.many = _wildcard(robot) or _wildcard(camera)
        self._saver = FrameSaver(save_dir, self.many)
        self.sources: dict[str, Source] = {}
        #: samples of robot/camera pairs beyond MAX_SOURCES (counted and dropped)
        self.refused_sources = 0
        self._preset_info: dict | None = None
        self.dropped = 0
        #: samples that could not be decoded (counted and dropped)
        self.bad_samples = 0
        #: why the decode thread stopped, when it did (the process then exits non-zero)
        self.failed: str | None = None
        self._q: DropOldestQueue = DropOldestQueue(maxsize=queue_size)
        self._lock = threading.Lock()
        self._views = FrameViews(self._lock)
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self.session = None
        self._sub = None

    @property
    def save_dir(self) -> Path | None:
        return self._saver.save_dir

    @save_dir.setter
    def save_dir(self, path: str | Path | None) -> None:
        self._saver.save_dir = Path(path) if path else None

    @property
    def saved(self) -> int:
        """Frames written under save_dir."""
        return self._saver.saved

    # -- the source the one-camera views (CLI lines, the top of snapshot()) are about ----------
    def primary(self) -> Source | None:
        """The named robot/camera; with a wildcard subscription, the first source heard."""
        if not self.many:
            return self.sources.get(f"{self.robot}/{self.camera}")
        return next(iter(self.sources.values()), None)

    @property
    def streams(self) -> dict[str, StreamStats]:
        src = self.primary()
        return src.streams if src is not None else new_streams()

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
        self._saver.prepare()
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
        self._q.put_dropping(item, self._count_drop)

    def _count_drop(self, old: Received) -> None:
        self.dropped += 1
        src = _key_parts(self.sources, old.key)[0]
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
                if src is not None and src.info_due(time.monotonic(), INFO_RETRY_MAX_S):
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
            src, parts = _key_parts(self.sources, key)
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
        with self._lock:
            src = self._source(robot, camera)
        if src is None:
            return None
        decode_into(src, stream, item.key, item.payload, att, self._lock, self._saver)
        latency_ms = (item.t_receive_ns - att.t_capture_ns) / 1e6
        with self._lock:
            src.streams[stream].add(self.clock(), att.seq, latency_ms)
        return src

    # -- views ----------------------------------------------------------------------------
    def snapshot(self) -> dict:
        now = self.clock()
        with self._lock:
            sources = {name: source_view(src, now) for name, src in sorted(self.sources.items())}
            objs = list(self.sources.values())
        for src in objs:
            self._views.annotate(sources[src.name], src)
        prim = self.primary()
        top = sources.get(prim.name) if prim is not None else None
        return {
            "robot": self.robot, "camera": self.camera,
            "streams": top["streams"] if top else {k: v.summary(now) for k, v in new_streams().items()},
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
        return self._views.image(self.sources, name, kind, seq)
