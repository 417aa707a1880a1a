"""The ground station's receiving side: subscribe, decode, keep the latest, optionally save.

Samples arrive on zenoh threads; the callback only copies the bytes into a small bounded
queue (the oldest is dropped when it is full, so a slow disk or decoder never backs up
zenoh), and one worker thread decodes. Every wait has a timeout.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..atomic import atomic_write
from ..zenoh import render, schema
from ..zenoh.session import SessionSettings, open_session
from ..classes import TABLES, SIX
from .monitor import StreamStats

log = logging.getLogger("arborseg.groundstation")


@dataclass
class Received:
    key: str
    payload: bytes
    attachment: bytes | None
    t_receive_ns: int


class GroundStation:
    def __init__(self, settings: SessionSettings, robot: str = "robot1", camera: str = "cam0",
                 save_dir: str | None = None, queue_size: int = 16) -> None:
        self.settings = settings
        self.robot, self.camera = robot, camera
        self.save_dir = Path(save_dir) if save_dir else None
        self.streams: dict[str, StreamStats] = {
            s: StreamStats(every_frame=s in (schema.LABELS, schema.MASKED_DEPTH)) for s in schema.STREAMS}
        self.info: dict | None = None
        self.stats_doc: dict | None = None
        self.fractions: dict[str, float] | None = None
        self.overlay_jpeg: bytes | None = None
        self.overlay_seq: int | None = None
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
        self._info_tried = 0.0
        self.session = None
        self._sub = None

    # -- lifecycle ------------------------------------------------------------------------
    def start(self, query_latest: bool = True) -> None:
        if self.save_dir is not None:
            for d in ("labels", "overlay", "masked_depth"):
                (self.save_dir / d).mkdir(parents=True, exist_ok=True)
        self.session = open_session(self.settings)
        self._worker = threading.Thread(target=self._work, name="groundstation-decode", daemon=True)
        self._worker.start()
        self._sub = self.session.declare_subscriber(schema.key(self.robot, self.camera, "*"), self._on_sample)
        if query_latest:
            self.query_latest()

    def query_info(self, timeout_s: float = 1.0) -> dict | None:
        """Ask for the info document (intrinsics, classes, palette) of the publisher."""
        for reply in self.session.get(schema.key(self.robot, self.camera, schema.INFO), timeout=timeout_s):
            if reply.ok is not None:
                try:
                    self.info = schema.decode_json(reply.ok.payload.to_bytes(), str(reply.ok.key_expr))
                except schema.SchemaError as exc:
                    log.warning("%s", exc)
        return self.info

    def query_latest(self, timeout_s: float = 2.0) -> int:
        """Ask the publishers for info and the latest sample of each stream (a late joiner's catch-up)."""
        n = 0
        for reply in self.session.get(schema.key(self.robot, self.camera, "*"), timeout=timeout_s):
            if reply.ok is None:
                continue
            s = reply.ok
            if schema.stream_of(s.key_expr) == schema.INFO:
                try:
                    self.info = schema.decode_json(s.payload.to_bytes(), str(s.key_expr))
                except schema.SchemaError as exc:
                    log.warning("%s", exc)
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
                    self._q.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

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
                self.handle(item)
                if self.info is None and time.monotonic() - self._info_tried > 1.0:
                    # a publisher appeared after we started: discover what it is
                    self._info_tried = time.monotonic()
                    self.query_info()
            except Exception as exc:  # noqa: BLE001 - any sample may be hostile: counted, dropped
                st = self.streams.get(schema.stream_of(item.key))
                if st is not None:
                    st.errors += 1
                self.bad_samples += 1
                if isinstance(exc, schema.SchemaError):
                    log.warning("%s", exc)
                else:
                    log.warning("%s: bad sample dropped (%s: %s)", item.key, type(exc).__name__, exc)

    def handle(self, item: Received) -> None:
        stream = schema.stream_of(item.key)
        if stream not in self.streams:
            return
        att = schema.Attachment.from_bytes(item.attachment, item.key)
        shape = (att.height, att.width)
        base = f"{att.seq:06d}"
        if stream == schema.LABELS:
            labels = schema.decode_labels(item.payload, item.key, shape)
            table = TABLES.get(att.classes.split("/")[0], SIX)
            with self._lock:
                self.fractions = render.class_fractions(labels, table)
            self._save("labels", base + ".png", item.payload)
        elif stream == schema.MASKED_DEPTH:
            schema.decode_depth_mm(item.payload, item.key, shape)
            self._save("masked_depth", base + ".png", item.payload)
        elif stream == schema.OVERLAY:
            rgb = schema.decode_jpeg(item.payload, item.key)
            with self._lock:
                self.overlay_jpeg, self.overlay_seq = item.payload, att.seq
            if self.save_dir is not None:
                self._save("overlay", base + ".png", schema.encode_png_rgb(rgb))
        elif stream == schema.STATS:
            doc = schema.decode_json(item.payload, item.key)
            with self._lock:
                self.stats_doc = doc
        latency_ms = (item.t_receive_ns - att.t_capture_ns) / 1e6
        with self._lock:
            self.streams[stream].add(time.monotonic(), att.seq, latency_ms)

    def _save(self, sub: str, name: str, data: bytes) -> None:
        if self.save_dir is None:
            return
        path = self.save_dir / sub / name
        k = 1
        while path.exists():
            # an edge that restarted counts seq from 0 again: keep what an earlier frame wrote
            path = self.save_dir / sub / f"{Path(name).stem}-{k}{Path(name).suffix}"
            k += 1
        atomic_write(path, data)  # a reader never sees half a file
        self.saved += 1

    # -- views ----------------------------------------------------------------------------
    def snapshot(self) -> dict:
        now = time.monotonic()
        with self._lock:
            streams = {k: v.summary(now) for k, v in self.streams.items()}
            return {
                "robot": self.robot, "camera": self.camera,
                "streams": streams,
                "class_fractions": self.fractions,
                "overlay_seq": self.overlay_seq,
                "edge_stats": self.stats_doc,
                "info": self.info,
                "saved": self.saved,
                "dropped_in_queue": self.dropped,
                "bad_samples": self.bad_samples,
            }

    def latest_overlay(self) -> tuple[int | None, bytes | None]:
        with self._lock:
            return self.overlay_seq, self.overlay_jpeg
