"""`arborseg mavlink monitor [URL]`: print the hints a mavlink sink sends."""
from __future__ import annotations

import json
import sys

from .common import positive_float


def register(sub) -> None:
    p = sub.add_parser("mavlink", help="MAVLink tools: monitor the hints a sink sends",
                       description="MAVLink tools for the 'mavlink' sink (docs/mavlink.md).")
    msub = p.add_subparsers(dest="mavlink_verb", metavar="TOOL")
    m = msub.add_parser("monitor", help="listen and print received hints",
                        description="Listen on a pymavlink connection string and print the obstacle sectors, "
                                    "leaf/wood fractions and leaf grids received (Ctrl-C stops).")
    m.add_argument("url", nargs="?", default="udpin:127.0.0.1:14550",
                   help="pymavlink connection string (default udpin:127.0.0.1:14550)")
    m.add_argument("--key", metavar="FILE", help="MAVLink 2 signing key file: accept only correctly signed messages")
    m.add_argument("--allow-unsigned", action="store_true", help="with --key, accept unsigned messages too")
    m.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds")
    m.add_argument("--json", action="store_true", help="one JSON object per event, and a SUMMARY object at the end")
    m.add_argument("--all", action="store_true", help="also print messages that are not our hints")
    m.set_defaults(func=monitor)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


HINTS = {"OBSTACLE_DISTANCE", "NAMED_VALUE_FLOAT", "LEAF_GRID", "LEAF_GRID_ERROR", "HEARTBEAT", "DISTANCE_SENSOR"}


def monitor(args) -> int:
    from ..mavlink.monitor import Monitor, describe
    from ..mavlink.signing import KeyFileError, load_key

    try:
        key = load_key(args.key) if args.key else None
        mon = Monitor(args.url, key=key, allow_unsigned=args.allow_unsigned)
        mon.open()
    except (KeyFileError, ValueError, OSError) as exc:
        print(f"arborseg: error: {exc}", file=sys.stderr)
        return 2
    print(f"listening on {args.url}" + (" (signed only)" if key and not args.allow_unsigned else ""),
          file=sys.stderr, flush=True)
    try:
        for ev in mon.events(args.duration):
            if args.json:
                print(json.dumps(ev), flush=True)
            elif ev["type"] in HINTS or args.all:
                line = describe(ev)
                if line:
                    print(line, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        summary = mon.summary()
        mon.close()
        if args.json:
            print(json.dumps(summary), flush=True)
        else:
            print(f"received: {summary['counts']}; bad data: {summary['bad_data']}", file=sys.stderr)
    return 0
