"""Test helper, run as its own process: publish analytic-scene frames with the real zenoh sink.

    python tests/zenoh_publish_helper.py --listen tcp/127.0.0.1:PORT --frames N [--fps F]
        [--wait-subscriber S] [--hold S] [--zenoh-config FILE] [--size WxH]

Prints one JSON line when the session is open ({"ready": true}) and one when all frames are
published ({"published": N, "matched": bool}); then keeps the session (and its queryable) alive
for --hold seconds or until stdin closes, whichever is first.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import select
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge.stage import StageContext  # noqa: E402
from edge.stages.scene import AnalyticSceneSource, SceneConfig  # noqa: E402
from edge.zenoh.publisher import ZenohConfig, ZenohPublisherSink  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--listen", required=True)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--size", default="64x48")
    p.add_argument("--wait-subscriber", type=float, default=0.0)
    p.add_argument("--hold", type=float, default=0.0)
    p.add_argument("--zenoh-config", default="")
    p.add_argument("--model-id", default="test-model")
    a = p.parse_args()
    w, h = (int(x) for x in a.size.split("x"))
    src = AnalyticSceneSource(SceneConfig(width=w, height=h, frames=a.frames))
    src.open(StageContext("scene"))
    cfg = ZenohConfig(listen=[a.listen], labels_from="gt", overlay_hz=1000.0, model_id=a.model_id,
                      zenoh_config=a.zenoh_config)
    cfg.validate()
    sink = ZenohPublisherSink(cfg)
    sink.open(StageContext("zenoh"))
    print(json.dumps({"ready": True}), flush=True)
    matched = False
    deadline = time.monotonic() + a.wait_subscriber
    while time.monotonic() < deadline:
        if sink.publishers["labels"].matching_status.matching:
            matched = True
            break
        time.sleep(0.02)
    if matched:
        time.sleep(0.3)  # the subscriber's declaration reached us; give its other routes a moment
    n = 0
    while (frame := src.read()) is not None:
        t = time.monotonic()
        # the sink reads the capture time from the frame: stamp it now, as a camera would
        frame = dataclasses.replace(frame, t_capture_ns=time.monotonic_ns())
        sink.consume(frame)
        n += 1
        time.sleep(max(0.0, 1.0 / a.fps - (time.monotonic() - t)))
    sink.flush()
    print(json.dumps({"published": n, "matched": matched}), flush=True)
    end = time.monotonic() + a.hold
    while time.monotonic() < end:
        r, _, _ = select.select([sys.stdin], [], [], 0.1)
        if r and not sys.stdin.readline():
            break
    sink.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
