"""`arborseg bench NAME [--json]`: timing figures."""
from __future__ import annotations

import importlib
import json
import sys

from ..bench import BENCHES


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: print timing figures (--json for one JSON object)",
                       description="Run a benchmark. Each prints a JSON object with --json.")
    bsub = p.add_subparsers(dest="bench", metavar="NAME")
    for name, (mod, helptext) in BENCHES.items():
        bp = bsub.add_parser(name, help=helptext, description=helptext)
        bp.add_argument("--json", action="store_true", help="print one JSON object")
        importlib.import_module(mod).add_arguments(bp)
        bp.set_defaults(func=main, bench_module=mod)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def main(args) -> int:
    mod = importlib.import_module(args.bench_module)
    try:
        result = mod.run(args)
    except ValueError as exc:
        print(f"arborseg: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>24}: {v:.3f}" if isinstance(v, float) else f"{k:>24}: {v}")
    return 0
