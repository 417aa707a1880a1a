"""`arborseg run`: run the configured stream graph."""
from __future__ import annotations

from .common import add_config_args, add_run_args, load_or_report, run_graph


def register(sub) -> None:
    p = sub.add_parser("run", help="run a stream graph from a config",
                       description="Run the stream graph. Without --config the embedded default graph runs.")
    add_config_args(p)
    add_run_args(p)
    p.add_argument("--out", metavar="DIR", help="write this run's files under DIR: each recorder and overlay sink "
                                                "into DIR/<its name> (default: the config's paths; the embedded "
                                                "default writes out/runs/<start time>/)")
    p.set_defaults(func=main)


def main(args) -> int:
    cfg = load_or_report(args.config, args.overrides)
    if cfg is None:
        return 2
    if args.out:
        outs = [f'{n}.out="{args.out}/{n}"' for n in cfg.graph.sinks if cfg.spec(n).kind in ("recorder", "overlay")]
        cfg = load_or_report(args.config, list(args.overrides) + outs)
        if cfg is None:
            return 2
    return run_graph(cfg, args)
