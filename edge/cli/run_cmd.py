"""`arborseg run`: run the configured stream graph."""
from __future__ import annotations

from .common import add_config_args, add_run_args, load_or_report, run_graph


def register(sub) -> None:
    p = sub.add_parser("run", help="run a stream graph from a config",
                       description="Run the stream graph. Without --config the embedded default graph runs.")
    add_config_args(p)
    add_run_args(p)
    p.set_defaults(func=main)


def main(args) -> int:
    cfg = load_or_report(args.config, args.overrides)
    if cfg is None:
        return 2
    return run_graph(cfg, args)
