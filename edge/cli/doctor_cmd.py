"""`arborseg doctor`: check that this box can run a profile, and say how to fix what is wrong."""
from __future__ import annotations

import sys

from .common import add_config_args


def register(sub) -> None:
    p = sub.add_parser("doctor", help="check libraries, cameras, model bundle, zenoh and MAVLink for a config",
                       description="Check what a config needs on this box: libraries, USB cameras and device access, "
                                   "the model bundle (loaded in onnxruntime), zenoh reachability and the MAVLink "
                                   "heartbeat. Prints OK/WARN/FAIL lines with a fix for each problem; exit status 1 "
                                   "if anything FAILs.")
    add_config_args(p)
    p.add_argument("--zenoh", action="append", metavar="ENDPOINT",
                   help="check this zenoh endpoint (e.g. tcp/10.0.0.2:7447) instead of the config's; repeatable")
    p.add_argument("--mavlink", action="append", metavar="URL",
                   help="check for a heartbeat on this MAVLink URL (udpin:0.0.0.0:14550, /dev/ttyACM0,57600) "
                        "instead of the config's; repeatable")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="seconds to wait per network check (default 2)")
    p.set_defaults(func=main)


def main(args) -> int:
    from ..doctor import FAIL, WARN, run_checks

    if args.timeout <= 0:
        print("arborseg: error: --timeout: must be > 0", file=sys.stderr)
        return 2
    checks = run_checks(args.config, args.overrides, zenoh=args.zenoh, mavlink=args.mavlink, timeout_s=args.timeout)
    for c in checks:
        print(c.line(), flush=True)
    fails = sum(c.status == FAIL for c in checks)
    warns = sum(c.status == WARN for c in checks)
    print(f"{len(checks)} checks: {fails} failed, {warns} warnings")
    return 1 if fails else 0
