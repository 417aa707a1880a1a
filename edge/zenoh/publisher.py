"""Sink 'zenoh': publishes labels, masked depth and stats of every frame, and previews.

The previews (overlay, color, depth) go out together, of the same frame, at most
overlay_hz times a second: they are for a human at the ground station.

Keys are arborseg/<robot>/<camera>/<stream> (docs/zenoh-schema.md). Publishing never
blocks the pipeline: frames go out with congestion control DROP, so a slow or dead
subscriber costs dropped samples, not a stalled graph. A stream nobody subscribes to is
not encoded; its latest frame is kept and encoded on demand when a late joiner queries.
A queryable on arborseg/<robot>/<camera>/* answers with the latest sample of each
stream and with the `info` document (intrinsics, classes, palette); a liveliness token
on arborseg/<robot>/<camera> says the camera is up.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..classes import TABLES
from ..drawing import overlay
from ..frame import Frame
from ..stage import NEWEST, StageContext
from . import render, schema
from .session import SessionSettings, open_session
from .stats import StatsWindow

LABEL_SOURCES = ("pred", "gt", "pred_or_gt")


@dataclass
class ZenohConfig(SessionSettings):
    robot: str = "robot1"
    camera: str = "cam0"
    #: which streams to publish (any of labels, masked_depth, overlay, stats, color, depth)
    streams: list[str] = field(default_factory=lambda: list(schema.STREAMS))
    #: pred = frame.labels (the model's); gt = frame.gt_labels (replay without a model); pred_or_gt = pred if present
    labels_from: str = "pred"
    #: model id put in every attachment and in stats ("" = unknown); replayed ground truth says "ground-truth"
    model_id: str = ""
    #: class table of the label ids (tree6 or tree4)
    classes: str = "tree6"
    #: previews (overlay, color, depth) per second at most (they are for humans and cost bandwidth)
    overlay_hz: float = 5.0
    #: JPEG quality of overlay and color
    overlay_quality: int = 80
    overlay_alpha: float = 0.5
    stats_period_s: float = 1.0
    #: PNG compression level 0-9 of labels and masked_depth (1: fast, ~8x smaller than raw)
    png_level: int = 1
    #: answer queries with the latest sample of each stream and the info document
    queryable: bool = True

    def validate(self) -> None:
        super().validate()
        schema.check_chunk("robot", self.robot)
        schema.check_chunk("camera", self.camera)
        bad = [s for s in self.streams if s not in schema.STREAMS]
        if bad:
            raise ValueError(f"streams: unknown stream(s) {bad} (known: {', '.join(schema.STREAMS)})")
        if self.labels_from not in LABEL_SOURCES:
            raise ValueError(f"labels_from: expected one of {', '.join(LABEL_SOURCES)}, got {self.labels_from!r}")
        if self.classes not in TABLES:
            raise ValueError(f"classes: expected one of {', '.join(TABLES)}, got {self.classes!r}")
        if not self.overlay_hz > 0:
            raise ValueError(f"overlay_hz: expected > 0, got {self.overlay_hz}")
        if not 1 <= self.overlay_quality <= 100:
            raise ValueError(f"overlay_quality: expected 1..100, got {self.overlay_quality}")
        if not 0.0 <= self.overlay_alpha <= 1.0:
            raise ValueError(f"overlay_alpha: expected 0..1, got {self.overlay_alpha}")
        if not self.stats_period_s > 0:
            raise ValueError(f"stats_period_s: expected > 0, got {self.stats_period_s}")
        if not 0 <= self.png_level <= 9:
            raise ValueError(f"png_level: expected 0..9, got {self.png_level}")


@dataclass
class _Latest:
    """The last frame of the stream graph and what of it has been encoded, for late joiners."""

    frame: Frame | None = None
    labels: np.ndarray | None = None
    model: str = ""
    encoded: dict[str, tuple[int, bytes, bytes]] = field(default_factory=dict)  # stream -> (seq, payload, attachment)


class ZenohPublisherSink:
    ROLE = "sink"
    Config = ZenohConfig
    @staticmethod
    def reads(config: ZenohConfig):
        labels = {"pred": "labels", "gt": "gt_labels", "pred_or_gt": ("labels", "gt_labels")}[config.labels_from]
        return ("rgb", "depth", labels)
    #: a ground station wants the newest frame, not a backlog
    input = NEWEST

    def __init__(self, config: ZenohConfig) -> None:
        self.cfg = config
        self.table = TABLES[config.classes]
        #: masked depth removes this table's leaf pixels (tree6: 5, tree4: 3)
        self.leaf = self.table.index("leaf")
        self.session = None
        self.publishers: dict[str, object] = {}
        self._queryable = None
        self._token = None
        self._lock = threading.Lock()
        self._latest = _Latest()
        self._last_preview_s = -1e9
        self._intrinsics: dict | None = None

    # -- lifecycle ------------------------------------------------------------------------
    def open(self, ctx: StageContext) -> None:
        import zenoh

        self.ctx = ctx
        c = self.cfg
        self.stats = StatsWindow(c.stats_period_s, model=c.model_id, classes=self.table.id)
        self.session = open_session(c)
        low = {s: zenoh.Priority.DATA_LOW for s in schema.PREVIEWS}
        for s in c.streams:
            self.publishers[s] = self.session.declare_publisher(
                schema.key(c.robot, c.camera, s), encoding=zenoh.Encoding(schema.ENCODINGS[s]),
                congestion_control=zenoh.CongestionControl.DROP, priority=low.get(s, zenoh.Priority.DATA),
                express=True,
            )
        if c.queryable:
            self._queryable = self.session.declare_queryable(schema.key(c.robot, c.camera, "*"), self._on_query)
        try:
            # while the session lives, `arborseg get --list` (or any liveliness query) sees this camera
            self._token = self.session.liveliness().declare_token(schema.liveliness_key(c.robot, c.camera))
        except Exception as exc:  # noqa: BLE001 - being listed is a convenience, never a reason not to publish
            ctx.log.warning("zenoh: no liveliness token for %s: %s", schema.liveliness_key(c.robot, c.camera), exc)
        ctx.log.info("zenoh: publishing %s on %s", ", ".join(c.streams), schema.key(c.robot, c.camera, "*"))

    def consume(self, frame: Frame) -> None:
        c = self.cfg
        labels, model = self._pick_labels(frame)
        now = time.monotonic()
        t_start = time.perf_counter_ns()
        if self._intrinsics is None:
            self._intrinsics = frame.intrinsics.to_dict()
        fractions = None
        if labels is None:
            self.stats.count("frames_without_labels")
        else:
            with self._lock:
                self._latest = _Latest(frame=frame, labels=labels, model=model,
                                       encoded={k: v for k, v in self._latest.encoded.items() if k == schema.STATS})
            fractions = render.class_fractions(labels, self.table)
            preview = now - self._last_preview_s >= 1.0 / c.overlay_hz
            if preview:
                self._last_preview_s = now
            for s in (schema.LABELS, schema.MASKED_DEPTH, *schema.PREVIEWS):
                if s not in self.publishers or (s in schema.PREVIEWS and not preview):
                    continue
                if not self._has_subscribers(s):
                    continue  # encoded later, if a late joiner asks
                payload, att = self._encode(s, frame, labels, model)
                self._put(s, payload, att)
                with self._lock:
                    if self._latest.frame is frame:
                        self._latest.encoded[s] = (frame.seq, payload, att)
        encode_ms = (time.perf_counter_ns() - t_start) / 1e6
        latency_ms = (time.monotonic_ns() - frame.t_capture_ns) / 1e6
        self.stats.add(now, frame.seq, frame.t_wall_ns, latency_ms, encode_ms, frame.marks, fractions)
        if self.stats.model != (model or c.model_id):
            self.stats.model = model or c.model_id
        if self.stats.due(now):
            self._publish_stats(now, frame)

    def flush(self) -> None:
        if self.session is not None and self.stats.pending():
            self._publish_stats(time.monotonic(), self._latest.frame)

    def close(self) -> None:
        session, self.session = self.session, None
        if session is None:
            return
        try:
            if self._token is not None:
                self._token.undeclare()
            if self._queryable is not None:
                self._queryable.undeclare()
            for p in self.publishers.values():
                p.undeclare()
        finally:
            self.publishers = {}
            self._queryable = None
            self._token = None
            session.close()

    # -- helpers --------------------------------------------------------------------------
    def _pick_labels(self, frame: Frame) -> tuple[np.ndarray | None, str]:
        src = self.cfg.labels_from
        if src in ("pred", "pred_or_gt") and frame.labels is not None:
            return frame.labels, self.cfg.model_id
        if src in ("gt", "pred_or_gt") and frame.gt_labels is not None:
            return frame.gt_labels, "ground-truth"
        return None, self.cfg.model_id

    def _has_subscribers(self, stream: str) -> bool:
        try:
            return bool(self.publishers[stream].matching_status.matching)
        except Exception:  # noqa: BLE001 - when unsure, publish
            return True

    def _attachment(self, stream: str, frame: Frame | None, model: str) -> bytes:
        if frame is None:
            return schema.Attachment(seq=-1, t_capture_ns=0, width=0, height=0, classes=self.table.id,
                                     model=model, stream=stream, t_publish_ns=time.time_ns()).to_bytes()
        wall, mono = time.time_ns(), time.monotonic_ns()
        # The capture instant on this host's wall clock, from the monotonic capture stamp: for a
        # camera it equals frame.t_wall_ns; for a replay it is when the frame was read, which is
        # what a subscriber's capture-to-receive latency means.
        t_capture = wall - (mono - frame.t_capture_ns)
        return schema.Attachment(seq=frame.seq, t_capture_ns=t_capture, width=frame.intrinsics.width,
                                 height=frame.intrinsics.height, classes=self.table.id, model=model, stream=stream,
                                 t_publish_ns=wall, t_source_ns=frame.t_wall_ns).to_bytes()

    def _encode(self, stream: str, frame: Frame, labels: np.ndarray, model: str) -> tuple[bytes, bytes]:
        c = self.cfg
        if stream == schema.LABELS:
            payload = schema.encode_labels(labels, c.png_level)
        elif stream == schema.MASKED_DEPTH:
            depth = frame.best_depth
            payload = schema.encode_depth_mm(render.masked_depth_mm(depth, labels, (self.leaf,)), c.png_level)
        elif stream == schema.OVERLAY:
            payload = schema.encode_jpeg(overlay(frame.rgb, labels, self.table, c.overlay_alpha),
                                         c.overlay_quality)
        elif stream == schema.COLOR:
            if frame.rgb.shape[:2] != labels.shape:
                raise ValueError(f"color: rgb is {frame.rgb.shape[:2]} but labels are {labels.shape} (HxW must match)")
            payload = schema.encode_jpeg(frame.rgb, c.overlay_quality)
        elif stream == schema.DEPTH:
            payload = schema.encode_depth_mm(render.masked_depth_mm(frame.best_depth, labels, ()), c.png_level)
        else:
            raise ValueError(stream)
        return payload, self._attachment(stream, frame, model)

    def _put(self, stream: str, payload: bytes, attachment: bytes) -> None:
        try:
            self.publishers[stream].put(payload, attachment=attachment)
        except Exception as exc:  # noqa: BLE001 - a failed send is counted, never fatal to the graph
            self.stats.count("put_errors")
            self.ctx.count("zenoh_put_errors", 1)
            self.ctx.log.debug("zenoh put on %s failed: %s", stream, exc)

    def _publish_stats(self, now: float, frame: Frame | None) -> None:
        doc = self.stats.emit(now)
        payload = schema.encode_json(doc)
        att = self._attachment(schema.STATS, frame, self.stats.model)
        with self._lock:
            self._latest.encoded[schema.STATS] = (-1 if frame is None else frame.seq, payload, att)
        if schema.STATS in self.publishers:
            self._put(schema.STATS, payload, att)

    def _info(self) -> bytes:
        c = self.cfg
        doc = schema.info_document(c.robot, c.camera, self._intrinsics, self.table.to_dict(),
                                   self._latest.model or c.model_id, render.DEPTH_SCALE)
        return schema.encode_json(doc)

    def _on_query(self, query) -> None:
        """Runs on a zenoh thread: reply with info and the latest sample of each matching stream."""
        import zenoh

        c = self.cfg
        asked = zenoh.KeyExpr(str(query.key_expr))
        try:
            info_key = schema.key(c.robot, c.camera, schema.INFO)
            if asked.intersects(zenoh.KeyExpr(info_key)):
                query.reply(info_key, self._info(), encoding=zenoh.Encoding(schema.ENCODINGS[schema.INFO]))
            for s in self.publishers:
                k = schema.key(c.robot, c.camera, s)
                if not asked.intersects(zenoh.KeyExpr(k)):
                    continue
                got = self._latest_sample(s)
                if got is not None:
                    query.reply(k, got[0], encoding=zenoh.Encoding(schema.ENCODINGS[s]), attachment=got[1])
        except Exception as exc:  # noqa: BLE001 - a bad query must not kill the zenoh thread
            self.ctx.log.warning("zenoh: query %s failed: %s", query.key_expr, exc)

    def _latest_sample(self, stream: str) -> tuple[bytes, bytes] | None:
        with self._lock:
            latest = self._latest
            have = latest.encoded.get(stream)
        if stream == schema.STATS:
            return None if have is None else (have[1], have[2])
        if latest.frame is None:
            return None
        if have is not None and have[0] == latest.frame.seq:
            return have[1], have[2]
        payload, att = self._encode(stream, latest.frame, latest.labels, latest.model)
        with self._lock:
            if self._latest is latest:
                latest.encoded[stream] = (latest.frame.seq, payload, att)
        return payload, att
