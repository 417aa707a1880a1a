"""The page's view of the sources: state, statistics, legend, the frame shown, and what the page
draws from the held frames (the MAVLink hint, the depth span, PNG pictures)."""
from __future__ import annotations

import threading

from ..zenoh import schema
from . import views
from .monitor import OFFLINE_AFTER_S
from .source import KEEP_FRAMES, Source

#: PNG pictures kept encoded per source
ENCODED_KEEP = 12


def source_view(src: Source, now: float) -> dict:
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


def _hint_inputs(src: Source, seq: int | None):
    labels = src.frames[schema.LABELS].get(seq)
    for stream in (schema.DEPTH, schema.MASKED_DEPTH):
        depth = src.frames[stream].get(seq)
        if labels is not None and depth is not None:
            return labels, depth, stream
    return labels, None, None


class FrameViews:
    """What is computed from a source's held frames, each cached on the source while its inputs
    are the very arrays held; the work runs outside ``lock``, the reads and cache writes inside."""

    def __init__(self, lock: threading.Lock) -> None:
        self._lock = lock

    def annotate(self, view: dict, src: Source) -> None:
        """Add the hint and the depth span of the frame ``view`` shows to a source_view."""
        seq = view["view"]["seq"]
        view["hint"], view["hint_note"] = self.hint(src, seq)
        span = self.depth_span(src, seq)
        view["view"]["depth_span_mm"] = None if span is None else list(span)

    def hint(self, src: Source, seq: int | None) -> tuple[dict | None, str]:
        """The MAVLink picture of frame ``seq`` of ``src`` and a note on what it rests on."""
        with self._lock:
            cached = src._hint
            labels, depth, stream = _hint_inputs(src, seq)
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

    def image(self, sources: dict[str, Source], name: str, kind: str,
              seq: int | None) -> tuple[int, str, bytes] | None:
        """(seq, content type, bytes) of one picture of source ``name`` (see GroundStation.view_image)."""
        with self._lock:
            src = sources.get(name)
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
                while len(src._encoded) > ENCODED_KEEP:
                    src._encoded.popitem(last=False)
        return seq, "image/png", cached
