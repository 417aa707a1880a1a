"""Decoding one received sample's payload into its source's state."""
from __future__ import annotations

import threading

from ..zenoh import render, schema
from . import views
from .saving import FrameSaver
from .source import Source


def decode_into(src: Source, stream: str, key: str, payload: bytes, att: schema.Attachment,
                lock: threading.Lock, saver: FrameSaver) -> None:
    """Decode ``payload`` of ``stream`` into ``src`` (under ``lock``) and save what is saved;
    raises on a payload that breaks the schema."""
    shape = (att.height, att.width)
    base = f"{att.seq:06d}"
    if stream == schema.LABELS:
        labels = schema.decode_labels(payload, key, shape)
        table = views.table_of(att.classes)
        fractions = render.class_fractions(labels, table)
        with lock:
            src.fractions, src.classes = fractions, att.classes
            src.keep(stream, att.seq, labels)
        saver.save(src, "labels", base + ".png", payload)
    elif stream in (schema.MASKED_DEPTH, schema.DEPTH):
        depth = schema.decode_depth_mm(payload, key, shape)
        with lock:
            src.keep(stream, att.seq, depth)
        if stream == schema.MASKED_DEPTH:
            saver.save(src, "masked_depth", base + ".png", payload)
    elif stream in (schema.OVERLAY, schema.COLOR):
        rgb = schema.decode_jpeg(payload, key)
        if rgb.shape[:2] != shape:
            raise schema.SchemaError(f"{key}: image is {rgb.shape[0]}x{rgb.shape[1]} (HxW), the "
                                     f"attachment says {shape[0]}x{shape[1]}")
        with lock:
            src.keep(stream, att.seq, payload)
        if stream == schema.OVERLAY and saver.save_dir is not None:
            saver.save(src, "overlay", base + ".png", schema.encode_png_rgb(rgb))
    elif stream == schema.STATS:
        doc = schema.decode_json(payload, key)
        with lock:
            src.stats_doc = doc
