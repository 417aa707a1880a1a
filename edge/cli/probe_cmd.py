"""`arborseg probe`: connected cameras (OAK, Kinect v2), library versions, what is missing."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("probe", help="list connected cameras, library versions and what is missing",
                       description="List connected OAK (depthai) and Kinect v2 (libfreenect2) devices, the versions "
                                   "of the libraries ArborSeg uses, and how to install what is missing. "
                                   "Always exits 0 unless --require finds nothing.")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--require", choices=("oakd", "kinect2", "any"),
                   help="exit 1 unless such a camera is connected (for scripts)")
    p.set_defaults(func=main)


def main(args) -> int:
    from ..cameras.probe import format_report, probe

    report = probe()
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    if args.require:
        kinds = ("oakd", "kinect2") if args.require == "any" else (args.require,)
        if not any(report[k]["devices"] for k in kinds):
            return 1
    return 0
