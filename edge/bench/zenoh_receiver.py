"""The receiving process of `arborseg bench zenoh` (spawned, never imported by the bench).

    python -m edge.bench.zenoh_receiver ENDPOINT

Subscribes to the bench's labels (PNG, decoded as a ground station does) and to the raw
baseline, records publish-to-receive latency per sample (wall clock: both processes run
on this host), and prints one JSON object when the bench says done (or after 60 s).
"""
from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np

from ..zenoh import schema
from ..zenoh.session import SessionSettings, open_session

ROBOT, CAMERA = "bench", "cam0"
RAW_KEY = "arborseg/bench/raw/labels"
DONE_KEY = "arborseg/bench/done"


def main(endpoint: str) -> int:
    lat = {"png": [], "raw": []}
    errors: list[str] = []
    done = threading.Event()

    def on_png(sample) -> None:
        try:
            att = schema.Attachment.from_bytes(sample.attachment.to_bytes(), str(sample.key_expr))
            schema.decode_labels(sample.payload.to_bytes(), str(sample.key_expr), (att.height, att.width))
            lat["png"].append((time.time_ns() - att.t_capture_ns) / 1e6)
        except schema.SchemaError as exc:
            errors.append(str(exc))

    def on_raw(sample) -> None:
        att = schema.Attachment.from_bytes(sample.attachment.to_bytes(), RAW_KEY)
        np.frombuffer(sample.payload.to_bytes(), np.uint8).reshape(att.height, att.width)
        lat["raw"].append((time.time_ns() - att.t_capture_ns) / 1e6)

    session = open_session(SessionSettings(listen=[], connect=[endpoint]))
    try:
        subs = [session.declare_subscriber(schema.key(ROBOT, CAMERA, schema.LABELS), on_png),
                session.declare_subscriber(RAW_KEY, on_raw),
                session.declare_subscriber(DONE_KEY, lambda s: done.set())]
        print(json.dumps({"ready": True}), flush=True)
        done.wait(timeout=60.0)
        for s in subs:
            s.undeclare()
    finally:
        session.close()
    print(json.dumps({"latency_ms": lat, "errors": errors[:5], "done": done.is_set()}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
