"""A zenoh client that knows only docs/zenoh-schema.md: no import of this project.

    python tests/zenoh_plain_client.py CONNECT_ENDPOINT ROBOT CAMERA SECONDS

Subscribes to arborseg/ROBOT/CAMERA/labels and .../stats for SECONDS, decodes them as the
document says (labels: 8-bit grayscale PNG of class ids; stats: UTF-8 JSON; attachment:
UTF-8 JSON), queries .../info, and prints one JSON object of what it found.
"""
import hashlib
import json
import sys
import threading
import time

import cv2
import numpy as np
import zenoh

endpoint, robot, camera, seconds = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
base = f"arborseg/{robot}/{camera}"
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("transport/shared_memory/enabled", "false")
conf.insert_json5("listen/endpoints", "[]")
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 250, "period_increase_factor": 1.5}')

labels, stats, lock = {}, [], threading.Lock()


def on_labels(sample):
    head = json.loads(sample.attachment.to_bytes().decode())
    img = cv2.imdecode(np.frombuffer(sample.payload.to_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
    with lock:
        labels[head["seq"]] = {
            "sha256": hashlib.sha256(np.ascontiguousarray(img).tobytes()).hexdigest(),
            "dtype": str(img.dtype), "shape": list(img.shape), "encoding": str(sample.encoding),
            "header": head,
        }


def on_stats(sample):
    with lock:
        stats.append({"doc": json.loads(sample.payload.to_bytes().decode()), "encoding": str(sample.encoding)})


with zenoh.open(conf) as session:
    subs = [session.declare_subscriber(f"{base}/labels", on_labels),
            session.declare_subscriber(f"{base}/stats", on_stats)]
    time.sleep(seconds)
    info = None
    for reply in session.get(f"{base}/info", timeout=2.0):
        if reply.ok is not None:
            info = json.loads(reply.ok.payload.to_bytes().decode())
    for s in subs:
        s.undeclare()

with lock:
    print(json.dumps({"labels": labels, "stats": stats, "info": info,
                      "imported_project": sorted(m for m in sys.modules if m.split(".")[0] in ("edge", "training"))}))
