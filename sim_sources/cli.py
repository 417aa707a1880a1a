"""`arborseg sim generate|stats|bench|species|sheet`: the synthetic-data verbs.

Plugged into the one CLI through the ``arborseg.verbs`` entry point; ``register`` builds only
the argument parser, and every heavy import (moderngl, the renderer) happens when a sub-verb
runs.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

PAPER_TREES = 40
PAPER_FRAMES = 720


from edge.sizes import size_arg as _size


def register(sub) -> None:
    p = sub.add_parser("sim", help="synthetic RGB-D tree data: generate, stats, bench",
                       description="Procedural broadleaf trees rendered as RGB + metric depth + labels (docs/sim.md).")
    s = p.add_subparsers(dest="sim_verb", metavar="SUBVERB")

    g = s.add_parser("generate", help="render a dataset: one recording per tree (resumable, deterministic)",
                     description="Render trees along the paper's spiral into OUT/<species>_<instance>/ recordings. "
                                 "Finished frames and trees are skipped, so an interrupted run continues where it stopped.")
    g.add_argument("--species", default="all",
                   help="'all' (the training presets; held-out ones are named explicitly), a comma-separated list of "
                        "preset names or .toml/.json files, or 'sampled': every tree its own parameters, drawn "
                        "around and between the presets of --pool")
    g.add_argument("--pool", default=None, metavar="LIST",
                   help="with --species sampled: the presets drawn from ('all' = the training presets, the default; "
                        "a held-out preset is refused)")
    g.add_argument("--vary", type=float, default=None, metavar="AMOUNT",
                   help="with --species sampled: scale of every spread, 0..2 (0 = blends of the presets only, under "
                        "a fixed look but for the sun azimuth; default 1)")
    g.add_argument("--weeping", type=float, default=None, metavar="SHARE",
                   help="with --species sampled: the share of trees (0..1, times min(vary, 1)) that hang their "
                        "twigs whatever their presets, so a pool without a weeping preset holds weeping crowns "
                        "(default 0)")
    g.add_argument("--instances", default=None, metavar="N|A-B|LIST",
                   help="instances per species: N (ids 0..N-1), a range A-B or a list 0,3,4. "
                        f"Default: the paper's {PAPER_TREES} trees spread over the species")
    g.add_argument("--frames", type=int, default=PAPER_FRAMES, help=f"frames per tree (default {PAPER_FRAMES})")
    g.add_argument("--size", type=_size, default=None, metavar="WxH", help="image size (default: the camera's own, 512x424)")
    g.add_argument("--camera", default="kinect_v2",
                   help="camera intrinsics: a preset (kinect_v2, oakd; resampled to --size) or FX,FY,CX,CY "
                        "(0-based, for the --size image)")
    g.add_argument("--out", required=True, help="output directory")
    g.add_argument("--workers", type=int, default=2, help="worker processes (default 2, one per core)")
    g.add_argument("--seed", type=int, default=0, help="dataset seed (same seed, same files)")
    g.add_argument("--png-level", type=int, default=1, help="PNG compression level 0-9 (default 1)")
    g.add_argument("--turns", type=float, default=6.0, help="turns of the spiral around each tree (default 6)")
    g.add_argument("--sweeps", type=float, default=3.0,
                   help="times the distance sweeps 8 m -> 1 m -> 8 m along the spiral (default 3)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=cmd_generate)

    st = s.add_parser("stats", help="class frequencies and the per-species split of a generated directory")
    st.add_argument("dir", help="a dataset directory (or one recording)")
    st.add_argument("--every", type=int, default=1, help="read every N-th frame (faster on big sets)")
    st.add_argument("--json", action="store_true", help="print one JSON object")
    st.set_defaults(func=cmd_stats)

    b = s.add_parser("bench", help="time render + write per frame (one worker process)")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.add_argument("--species", default="all",
                   help="species to time: 'all' (default), a comma-separated list; 'sampled' = sampled trees 0-4")
    b.add_argument("--size", type=_size, default=(512, 424), metavar="WxH")
    b.add_argument("--frames", type=int, default=10, help="frames to time per species (spread over the spiral)")
    b.set_defaults(func=cmd_bench)

    sp = s.add_parser("species", help="list the bundled species presets (held-out ones marked)")
    sp.set_defaults(func=cmd_species)

    sh = s.add_parser("sheet", help="render a contact sheet of species (RGB over labels) into a PNG")
    sh.add_argument("--species", default="all")
    sh.add_argument("--instance", type=int, default=0)
    sh.add_argument("--seed", type=int, default=0)
    sh.add_argument("--out", default="docs/sim-species.png")
    sh.set_defaults(func=cmd_sheet)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _err(msg: str) -> int:
    print(f"arborseg: error: {msg}", file=sys.stderr)
    return 2


def parse_instances(text: str | None, n_species: int) -> list[int]:
    if text is None:
        # the paper's 40 trees over 6 species: at least 5 instances each (7 when fewer species)
        return list(range(max(5, -(-PAPER_TREES // max(n_species, 1)))))
    text = text.strip()
    try:
        if "-" in text:
            a, b = (int(x) for x in text.split("-"))
            return list(range(a, b + 1))
        if "," in text:
            return sorted({int(x) for x in text.split(",") if x.strip()})
        n = int(text)
    except ValueError:
        raise ValueError(f"--instances: expected N, A-B or a list, got {text!r}") from None
    if n < 1:
        raise ValueError(f"--instances: must be >= 1, got {n}")
    return list(range(n))


def cmd_generate(args) -> int:
    from .camera import camera_intrinsics
    from .dataset import generate, plan_jobs, write_manifest
    from .render import RendererUnavailable, egl_available
    from .sampling import SAMPLED, Sampling
    from .species import SpeciesError, names_of, resolve_list

    specs = names_of(args.species)
    sampling = None
    try:
        if not specs:
            resolve_list(args.species)  # names what is available
        presets = [s for s in specs if s != SAMPLED]
        if presets:
            resolve_list(",".join(presets))
        if SAMPLED in specs:
            sampling = Sampling(pool=tuple(names_of(args.pool)) if args.pool else (),
                                vary=1.0 if args.vary is None else args.vary,
                                weeping=0.0 if args.weeping is None else args.weeping)
            sampling.presets()  # a held-out, unknown or bad pool preset fails here, before any render
        elif args.pool is not None or args.vary is not None or args.weeping is not None:
            raise ValueError("--pool, --vary and --weeping apply to --species sampled")
        instances = parse_instances(args.instances, len(specs))
        intr = camera_intrinsics(args.camera, args.size)
    except (SpeciesError, ValueError) as exc:
        return _err(str(exc))
    if args.frames < 1:
        return _err(f"--frames: must be >= 1, got {args.frames}")
    if args.workers < 1:
        return _err(f"--workers: must be >= 1, got {args.workers}")
    ok, why = egl_available()
    if not ok:
        return _err(why)
    # the default instance list covers the paper's 40 trees: drop the extra ones of the last species
    from .camera import Spiral

    spiral = Spiral(frames=args.frames, turns=args.turns, sweeps=args.sweeps)
    try:
        spiral.validate()
    except ValueError as exc:
        return _err(str(exc))
    if not 0 <= args.png_level <= 9:
        return _err(f"--png-level: expected 0..9, got {args.png_level}")
    jobs = plan_jobs(specs, instances, args.frames, intr.size, args.camera, args.out, args.seed, spiral, sampling)
    if args.instances is None:
        jobs = jobs[:PAPER_TREES] if len(jobs) > PAPER_TREES else jobs
    settings = {"species": specs, "instances": instances, "frames": args.frames, "size": list(intr.size),
                "camera": args.camera, "seed": args.seed, "png_level": args.png_level,
                "turns": args.turns, "sweeps": args.sweeps}
    if sampling is not None:
        settings["sampling"] = sampling.describe()
    if args.png_level != 1:
        import dataclasses

        jobs = [dataclasses.replace(j, png_level=args.png_level) for j in jobs]
    write_manifest(Path(args.out), jobs, settings)
    try:
        summary = generate(jobs, workers=args.workers, show_progress=not args.quiet)
    except RendererUnavailable as exc:
        return _err(str(exc))
    except (RuntimeError, ValueError, OSError) as exc:  # a locked tree, a dead worker, a bad recording
        return _err(f"{type(exc).__name__}: {exc}")
    except KeyboardInterrupt:
        print("interrupted: rerun the same command to continue", file=sys.stderr)
        return 130
    print(json.dumps(summary))
    return 0


def cmd_stats(args) -> int:
    from .stats import dataset_stats, format_stats

    try:
        s = dataset_stats(Path(args.dir), every=max(1, args.every))
    except (ValueError, OSError) as exc:
        return _err(str(exc))
    print(json.dumps(s) if args.json else format_stats(s))
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench
    from .render import RendererUnavailable

    try:
        result = run_bench(args.species, args.size, args.frames)
    except RendererUnavailable as exc:
        return _err(str(exc))
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            if isinstance(v, dict):
                for sk, sv in v.items():
                    print(f"{k + '.' + sk:>40}: {sv}")
            else:
                print(f"{k:>40}: {v:.3f}" if isinstance(v, float) else f"{k:>40}: {v}")
    return 0


def cmd_species(args) -> int:
    from .species import available, load

    for n in available():
        sp = load(n)
        mark = "  [held out: not in 'all' nor in the sampling pool]" if sp.held_out else ""
        print(f"{n:20s} levels {sp.levels}  shape {sp.shape}  {sp.description}{mark}")
    return 0


def cmd_sheet(args) -> int:
    from .render import RendererUnavailable
    from .sheet import contact_sheet
    from .species import SpeciesError, resolve_list

    try:
        species = resolve_list(args.species)
        path = contact_sheet(species, args.out, instance=args.instance, seed=args.seed)
    except (SpeciesError, RendererUnavailable) as exc:
        return _err(str(exc))
    print(path)
    return 0
