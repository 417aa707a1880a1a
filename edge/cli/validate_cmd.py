"""`arborseg validate FILE`: check a config without running it."""
from __future__ import annotations

from .common import add_config_args, load_or_report


def register(sub) -> None:
    p = sub.add_parser("validate", help="check a config file without running it",
                       description="Validate a config: unknown tables or keys and wrong types are reported with their key path.")
    p.add_argument("file", nargs="?", help="TOML config (default: the embedded default config)")
    add_config_args(p)
    p.set_defaults(func=main)


def main(args) -> int:
    cfg = load_or_report(args.file or args.config, args.overrides)
    if cfg is None:
        return 2
    g = cfg.graph
    chain = " -> ".join([g.source, *g.stages]) + " -> [" + ", ".join(g.sinks) + "]"
    print(f"ok: {chain} ({g.mode}, policy {g.policy}, queue {g.queue_size})")
    return 0
