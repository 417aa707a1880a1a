"""`arborseg demo`: the project's main job on the bundled recording, with the stats table."""
from __future__ import annotations

import shutil
from pathlib import Path

from .common import add_config_args, error, load_or_report, run_graph


def register(sub) -> None:
    p = sub.add_parser("demo", help="replay the bundled recording through the default graph",
                       description="Replay data/demo through the default graph into out/demo-recording and print the stats.")
    p.add_argument("--out", default="out/demo-recording", help="where the demo's recording goes (replaced)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.add_argument("--frames", type=int, help="stop after N frames")
    p.add_argument("--duration", type=float, help="stop after S seconds")
    p.add_argument("--quiet", action="store_true")
    add_config_args(p)
    p.set_defaults(func=main)


def main(args) -> int:
    cfg = load_or_report(args.config, list(args.overrides) + [f'recorder.out="{args.out}"'])
    if cfg is None:
        return 2
    src = cfg.spec(cfg.graph.source).config
    if getattr(src, "path", None) and not Path(src.path).exists():
        error(f"{src.path}: the demo recording is missing; run from the repository root")
        return 2
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    print(f"demo: {cfg.graph.source} {getattr(src, 'path', '')} -> {' -> '.join(cfg.graph.stages) or '(no stages)'} -> {', '.join(cfg.graph.sinks)}")
    return run_graph(cfg, args)
