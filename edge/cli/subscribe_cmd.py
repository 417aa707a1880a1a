"""`arborseg subscribe`: the ground station (edge.groundstation)."""
from __future__ import annotations

import json
import signal
import sys
import threading
import time

from .common import positive_float, positive_int


def register(sub) -> None:
    p = sub.add_parser("subscribe", help="ground station: receive what an edge publishes over zenoh",
                       description="Subscribe to arborseg/<robot>/<camera>/* and print per-stream rate, "
                       "capture-to-receive latency and class fractions once a second.")
    p.add_argument("--connect", action="append", metavar="PROTO/HOST:PORT",
                   help="endpoint of the edge (or a router); repeatable (default tcp/127.0.0.1:7447)")
    p.add_argument("--listen", action="append", default=[], metavar="PROTO/HOST:PORT",
                   help="also listen here, so an edge can connect to the station (default: nowhere)")
    p.add_argument("--mode", default="peer", choices=("peer", "client"), help="zenoh mode (default peer)")
    p.add_argument("--robot", default="robot1", help="robot name in the key (default robot1; '*' for every robot: "
                   "each robot/camera heard is listed and shown on its own)")
    p.add_argument("--camera", default="cam0", help="camera name in the key (default cam0; '*' for all)")
    p.add_argument("--save", metavar="DIR", help="write labels/, overlay/ (PNG) and masked_depth/ under DIR "
                   "(under DIR/ROBOT/CAMERA/ when --robot or --camera is a wildcard)")
    p.add_argument("--serve", type=int, metavar="PORT", help="serve the live operator page on http://127.0.0.1:PORT/ (0: any free port)")
    p.add_argument("--zenoh-config", metavar="FILE", default="", help="zenoh JSON5 config (TLS, access control)")
    p.add_argument("--shm", action="store_true", help="allow zenoh shared memory (same-host only)")
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds")
    p.add_argument("--frames", type=positive_int, metavar="N", help="stop after N label frames")
    p.add_argument("--interval", type=float, default=1.0, metavar="S", help="seconds between status prints (default 1)")
    p.add_argument("--json", action="store_true", help="status lines to stderr; one JSON summary on stdout at exit")
    p.set_defaults(func=main)


def main(args) -> int:
    from ..groundstation.monitor import edge_state, format_fractions, format_line
    from ..zenoh.session import SessionSettings

    settings = SessionSettings(mode=args.mode, listen=list(args.listen),
                               connect=list(args.connect or ["tcp/127.0.0.1:7447"]),
                               shared_memory=args.shm, zenoh_config=args.zenoh_config)
    try:
        settings.validate()
    except ValueError as exc:
        print(f"arborseg: error: subscribe --{exc}", file=sys.stderr)
        return 2
    from ..groundstation.station import GroundStation

    out = sys.stderr if args.json else sys.stdout
    station = GroundStation(settings, robot=args.robot, camera=args.camera, save_dir=args.save)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    page = None
    try:
        try:
            station.start()
        except ConnectionError as exc:
            print(f"arborseg: error: {exc}", file=sys.stderr)
            return 1
        if args.serve is not None:
            from ..groundstation.page import LivePage

            try:
                page = LivePage(args.serve, station)
            except OSError as exc:
                print(f"arborseg: error: --serve {args.serve}: {exc.strerror}", file=sys.stderr)
                return 2
            page.start()
            print(f"serving {page.url}", file=out, flush=True)
        t0 = time.monotonic()
        next_print = t0 + args.interval
        while not stop.is_set():
            stop.wait(0.05)
            now = time.monotonic()
            snap = None
            if now >= next_print:
                snap = station.snapshot()
                several = len(snap["sources"]) > 1
                for src in snap["sources"] if several else [snap]:
                    if several:
                        print(f"-- {src['key']} ({src['state']})", file=out)
                    state = edge_state(src["streams"], now - t0)
                    if state:
                        print(f"{state} (connecting to {', '.join(settings.connect)})", file=out)
                    for name, s in src["streams"].items():
                        print(format_line(name, s), file=out)
                    print(format_fractions(src["class_fractions"]), file=out, flush=True)
                next_print = now + args.interval
            if args.duration is not None and now - t0 >= args.duration:
                break
            if args.frames is not None and station.labels_received() >= args.frames:
                break
            if station.failed is not None:
                break
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if page is not None:
            page.stop()
        station.stop()
    snap = station.snapshot()
    if args.json:
        print(json.dumps(snap))
    if not any(st["received"] for src in snap["sources"] for st in src["streams"].values()):
        waited = time.monotonic() - t0
        print(f"arborseg: subscribe: nothing arrived in {waited:.0f} s from {', '.join(settings.connect)} "
              f"(robot {args.robot}, camera {args.camera}): is the edge running there, and does its access "
              "control admit this client?", file=sys.stderr)
    if station.failed is not None:
        print(f"arborseg: error: subscribe: {station.failed}", file=sys.stderr)
        return 1
    return 0
