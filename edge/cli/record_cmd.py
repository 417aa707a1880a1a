"""`arborseg record`: record a source into the recording format."""
from __future__ import annotations

from ..stage import declared
from .common import add_config_args, add_run_args, error, load_or_report, run_graph


def register(sub) -> None:
    p = sub.add_parser("record", help="record a source into a recording directory",
                       description="Record frames from a source (its settings from the config and --set) into --out.")
    p.add_argument("--source", required=True, metavar="KIND", help="source kind or config table name (e.g. scene, recorded)")
    p.add_argument("--out", required=True, metavar="DIR", help="output recording directory")
    p.add_argument("--append", action="store_true", help="continue an existing recording")
    add_config_args(p)
    add_run_args(p)
    p.set_defaults(func=main)


def main(args) -> int:
    overrides = list(args.overrides) + [
        f"graph.source={args.source}",
        "graph.stages=[]",
        "graph.sinks=[\"record_out\"]",
        "record_out.kind=recorder",
        f"record_out.out={_quote(args.out)}",
        f"record_out.mode={'append' if args.append else 'new'}",
    ]
    cfg = load_or_report(args.config, overrides)
    if cfg is None:
        return 2
    if declared(cfg.spec(args.source).cls).role != "source":
        error(f"--source {args.source}: not a source")
        return 2
    return run_graph(cfg, args)


def _quote(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'
