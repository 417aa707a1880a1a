"""`arborseg mavlink monitor [URL]`: print the hints a sink sends, and the link's status."""
from __future__ import annotations

import json
import signal
import sys
import threading

from .common import positive_float


def register(sub) -> None:
    p = sub.add_parser("mavlink", help="MAVLink tools: monitor the hints a sink sends",
                       description="MAVLink tools for the 'mavlink' sink (docs/mavlink.md).")
    msub = p.add_subparsers(dest="mavlink_verb", metavar="TOOL")
    m = msub.add_parser("monitor", help="listen and print received hints and the link status",
                        description="Listen on a pymavlink connection string and print the obstacle sectors, "
                                    "leaf/wood fractions and leaf grids received, with MAVLink's enum names, and "
                                    "every --status seconds the link status: heartbeat seen or lost, packet loss "
                                    "from sequence numbers, per-message rates (Ctrl-C stops).")
    m.add_argument("url", nargs="?", default="udpin:127.0.0.1:14550",
                   help="pymavlink connection string (default udpin:127.0.0.1:14550)")
    m.add_argument("--key", metavar="FILE", help="MAVLink 2 signing key file: accept only correctly signed messages")
    m.add_argument("--allow-unsigned", action="store_true", help="with --key, accept unsigned messages too")
    m.add_argument("--duration", type=positive_float, metavar="S",
                   help="stop after S seconds (exit status 1 if nothing was received)")
    m.add_argument("--json", action="store_true",
                   help="one JSON object per event (STATUS objects only with --status), and a SUMMARY at the end")
    m.add_argument("--all", action="store_true", help="also print messages that are not our hints")
    m.add_argument("--status", type=positive_float, metavar="S",
                   help="seconds between link-status blocks (default 2; with --json: none unless given)")
    m.add_argument("--status-only", action="store_true", help="print the link status only, no message lines")
    m.add_argument("--window", type=positive_float, default=5.0, metavar="S",
                   help="sliding window of the message rates (default 5 s)")
    m.add_argument("--lost-after", type=positive_float, default=3.0, metavar="S",
                   help="a sender without a heartbeat for S seconds is lost (default 3)")
    m.set_defaults(func=monitor)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


HINTS = {"OBSTACLE_DISTANCE", "NAMED_VALUE_FLOAT", "LEAF_GRID", "LEAF_GRID_ERROR", "HEARTBEAT", "DISTANCE_SENSOR"}


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1])) or "nothing"


def monitor(args) -> int:
    from ..mavlink.monitor import Monitor, describe, format_status
    from ..mavlink.signing import KeyFileError, load_key

    try:
        key = load_key(args.key) if args.key else None
        mon = Monitor(args.url, key=key, allow_unsigned=args.allow_unsigned, window_s=args.window,
                      lost_after_s=args.lost_after)
        mon.open()
    except (KeyFileError, ValueError, OSError) as exc:
        print(f"arborseg: error: {exc}", file=sys.stderr)
        return 2
    print(f"listening on {args.url}" + (" (signed only)" if key and not args.allow_unsigned else ""),
          file=sys.stderr, flush=True)
    status_every = args.status if args.status is not None or args.json else 2.0
    # Ctrl-C and SIGTERM end the loop between two messages, so the last line is whole and the
    # summary follows it
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for ev in mon.events(args.duration, status_every_s=status_every, stop=stop):
            if args.json:
                if ev["type"] == "STATUS" or not args.status_only:
                    print(json.dumps(ev), flush=True)
            elif ev["type"] == "STATUS":
                print(format_status(ev), flush=True)
            elif (ev["type"] in HINTS or args.all) and not args.status_only:
                line = describe(ev)
                if line:
                    print(line, flush=True)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        summary = mon.summary()
        mon.close()
    if args.json:
        print(json.dumps(summary), flush=True)
    else:
        print(format_status({"url": args.url, **summary["link"]}), file=sys.stderr)
        bad = _counts(summary["bad_data"])
        print(f"received: {_counts(summary['counts'])}; bad data: {bad}", file=sys.stderr)
    if not summary["counts"] and args.duration is not None:
        print(f"arborseg: mavlink monitor: nothing received on {args.url} in {args.duration:g} s", file=sys.stderr)
        return 1
    return 0
