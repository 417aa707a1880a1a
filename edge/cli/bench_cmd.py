"""`arborseg bench NAME [--json]`: timing figures."""
from __future__ import annotations

import importlib
import json
import sys

from ..bench import BENCHES


def _all_benches() -> dict[str, tuple[str, str]]:
    """edge's own benches plus those other packages register (entry-point group arborseg.benches)."""
    from importlib import metadata

    out = dict(BENCHES)
    try:
        for ep in metadata.entry_points(group="arborseg.benches"):
            out.setdefault(ep.name, (ep.value, f"({ep.value})"))
    except Exception:  # noqa: BLE001 - a broken plug-in must not break edge's benches
        pass
    return out


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: print timing figures (--json for one JSON object)",
                       description="Run a benchmark. Each prints a JSON object with --json.")
    bsub = p.add_subparsers(dest="bench", metavar="NAME")
    for name, (mod, helptext) in _all_benches().items():
        try:
            module = importlib.import_module(mod)
        except ImportError as exc:
            bsub.add_parser(name, help=f"unavailable: {exc}")
            continue
        doc = (module.__doc__ or helptext).strip().splitlines()[0]
        bp = bsub.add_parser(name, help=helptext if not helptext.startswith("(") else doc, description=doc)
        bp.add_argument("--json", action="store_true", help="print one JSON object")
        module.add_arguments(bp)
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
