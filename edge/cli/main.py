"""`arborseg VERB ...` — the one command line.

Verbs import their heavy dependencies only when they run: `arborseg run` starts without
torch, and `--help` of any verb imports nothing heavy. Verbs of the training and sim
packages plug in through the ``arborseg.verbs`` entry-point group, so edge never imports
them; a plug-in module is loaded only when its verb is named.
"""
from __future__ import annotations

import argparse
import sys
from importlib import metadata

from .. import __version__

CORE_VERBS = {
    "run": ("edge.cli.run_cmd", "run a stream graph from a config"),
    "record": ("edge.cli.record_cmd", "record a source into a recording directory"),
    "validate": ("edge.cli.validate_cmd", "check a config file without running it"),
    "bench": ("edge.cli.bench_cmd", "benchmarks: print timing figures (--json for one JSON object)"),
    "demo": ("edge.cli.demo_cmd", "replay the bundled recording through the default graph"),
    "export-mcap": ("edge.cli.export_mcap_cmd", "export a recording as an MCAP file for Foxglove"),
    "hha": ("edge.cli.hha_cmd", "encode depth PNGs as HHA / HA images (single frame or batch)"),
    "subscribe": ("edge.cli.subscribe_cmd", "ground station: receive what an edge publishes over zenoh"),
    "get": ("edge.cli.get_cmd", "ask live edges over zenoh for their info / stats, or list them (--list)"),
    "probe": ("edge.cli.probe_cmd", "list connected cameras, library versions and what is missing"),
    "mavlink": ("edge.cli.mavlink_cmd", "MAVLink tools: monitor the hints a sink sends"),
    "doctor": ("edge.cli.doctor_cmd", "check a deployed box: libraries, cameras, model bundle, zenoh, MAVLink"),
}


def _plugin_verbs() -> dict[str, metadata.EntryPoint]:
    try:
        eps = metadata.entry_points(group="arborseg.verbs")
    except Exception:  # noqa: BLE001 - a broken install must not break the core verbs
        return {}
    return {ep.name: ep for ep in eps}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    import importlib

    p = argparse.ArgumentParser(
        prog="arborseg",
        description="ArborSeg: live tree-part segmentation from RGB-D. See README.md.",
    )
    p.add_argument("--version", action="version", version=f"arborseg {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = p.add_subparsers(dest="verb", metavar="VERB")
    verbs = CORE_VERBS
    plugins = _plugin_verbs()
    for name, (mod, helptext) in verbs.items():
        if only is None or only == name:
            importlib.import_module(mod).register(sub)
        else:
            sub.add_parser(name, help=helptext, add_help=False)
    for name, ep in sorted(plugins.items()):
        if name in verbs:
            continue
        module = ep.value.split(":")[0]
        if only == name:
            try:
                ep.load()(sub)
            except (ImportError, AttributeError) as exc:
                sp = sub.add_parser(name, help=f"unavailable: {exc}")
                sp.set_defaults(func=lambda a, exc=exc, m=module: _unavailable(m, exc))
        elif _module_present(module):
            sub.add_parser(name, help=f"({module}) see 'arborseg {name} --help'", add_help=False)
    return p


def _module_present(module: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(module) is not None
    except ImportError:
        return False


def _unavailable(module: str, exc: BaseException) -> int:
    print(f"arborseg: error: this verb needs {module}, which failed to import: {exc}\n"
          f"  install the extras it needs, e.g. pip install -e '.[train,sim]'", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    import logging

    argv = list(sys.argv[1:] if argv is None else argv)
    verb = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(only=verb)
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if args.verb is None else 2
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        return 130
    except ModuleNotFoundError as exc:
        from ..optional import missing_module_hint

        print(f"arborseg: error: {args.verb}: {missing_module_hint(exc)}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
