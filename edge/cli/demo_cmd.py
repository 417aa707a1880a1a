"""`arborseg demo`: the project's main job on the bundled recording, with the stats table."""
from __future__ import annotations

import shutil
from pathlib import Path

from .common import add_config_args, error, load_or_report, positive_float, positive_int, run_graph


def register(sub) -> None:
    p = sub.add_parser("demo", help="replay the bundled recording through the default graph",
                       description="Replay data/demo through the default graph into out/demo-recording and print the stats.")
    p.add_argument("--out", default="out/demo-recording", help="where the demo's recording goes (replaced)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.add_argument("--frames", type=positive_int, help="stop after N frames")
    p.add_argument("--duration", type=positive_float, help="stop after S seconds (default: 10 s of the looped recording)")
    p.add_argument("--quiet", action="store_true")
    add_config_args(p)
    p.set_defaults(func=main)


def main(args) -> int:
    overrides = [f'recorder.out="{args.out}"', f'overlay.out="{Path(args.out).parent / "demo-overlay"}"']
    if args.frames is None and args.duration is None:
        # The bundled recording is 48 frames (1.6 s at 30 Hz): loop it for a demo one can watch.
        args.duration = 10.0
        overrides.append("synthetic.loop=true")
    cfg = load_or_report(args.config, overrides + list(args.overrides))
    if cfg is None:
        return 2
    src = cfg.spec(cfg.graph.source).config
    if getattr(src, "path", None) and not Path(src.path).exists():
        error(f"{src.path}: the demo recording is missing; run from the repository root")
        return 2
    for out in (Path(args.out), Path(args.out).parent / "demo-overlay"):
        if out.exists():
            shutil.rmtree(out)
    print(f"demo: {cfg.graph.source} {getattr(src, 'path', '')} -> {' -> '.join(cfg.graph.stages) or '(no stages)'} -> {', '.join(cfg.graph.sinks)}")
    return run_graph(cfg, args)
