"""Pieces shared by the verbs that run a graph: config loading, signals, status line."""
from __future__ import annotations

import json
import signal
import sys
from contextlib import contextmanager

from ..config import ConfigError, instantiate, load_config
from ..metrics import GraphMetrics, format_drops, format_table
from ..optional import missing_module_hint
from ..progress import LiveLine


def add_config_args(p) -> None:
    p.add_argument("--config", metavar="FILE", help="TOML config (default: the embedded default config)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="STAGE.KEY=VALUE",
                   help="override a config key; repeatable (e.g. --set recorded.loop=true)")


def positive_int(text: str) -> int:
    import argparse

    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number > 0, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a whole number > 0, got {v}")
    return v


def positive_float(text: str) -> float:
    import argparse
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return v


def add_run_args(p) -> None:
    p.add_argument("--frames", type=positive_int, metavar="N", help="stop after N source frames")
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds")
    p.add_argument("--json", action="store_true", help="print a JSON summary at exit (and nothing else on stdout)")
    p.add_argument("--quiet", action="store_true", help="no stats table at exit")


def error(msg: str) -> None:
    """Each line of ``msg`` as its own error line (a config file reports all its mistakes)."""
    for line in str(msg).splitlines() or [""]:
        print(f"arborseg: error: {line}", file=sys.stderr)


def load_or_report(path, overrides):
    try:
        return load_config(path, overrides)
    except ConfigError as exc:
        error(str(exc))
        return None


@contextmanager
def stop_on_signals(runner):
    """SIGINT/SIGTERM ask the runner to stop gracefully (a second one stops at once)."""

    def handler(signum, frame):
        runner.request_stop()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


class StatusLine:
    """A live one-line status on a TTY (stderr): frames, fps, drops, latency."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._line = LiveLine(enabled=enabled)

    def __call__(self, m: GraphMetrics) -> None:
        if not self.enabled:
            return
        s = m.summary(anatomy=False)
        fps = "-" if s["fps"] is None else f"{s['fps']:.1f}"
        lat = "-" if s["latency_p50_ms"] is None else f"{s['latency_p50_ms']:.1f}"
        q = s.get("quality", {})
        acc = f"  acc {q['tree_accuracy']:.3f}" if "tree_accuracy" in q else ""
        leaf = q.get("class_fractions", {}).get("leaf")
        leaf = f"  leaf {100 * leaf:.0f}%" if leaf is not None else ""
        self._line.show(f"{s['frames']} frames  {fps} fps  drops {format_drops(s)}  latency p50 {lat} ms{acc}{leaf}")

    def done(self) -> None:
        self._line.end()


def run_graph(cfg, args) -> int:
    """Build, run and report a graph; the exit status of `run` and `record`."""
    from ..runner import GraphError, GraphOptions, GraphRunner

    opts = GraphOptions.from_config(cfg.graph, max_frames=args.frames, duration_s=args.duration)
    try:
        runner = GraphRunner(instantiate(cfg), opts)
    except (ValueError, TypeError) as exc:
        error(str(exc))
        return 2
    from ..sdnotify import SystemdNotifier

    status = StatusLine(enabled=sys.stderr.isatty() and not args.json)
    systemd = SystemdNotifier()

    def on_tick(metrics):
        status(metrics)
        systemd.on_tick(metrics)

    rc = 0
    summary = None
    with stop_on_signals(runner):
        try:
            summary = runner.run(on_tick=on_tick)
        except GraphError as exc:
            status.done()
            hint = f" ({missing_module_hint(exc.exc)})" if isinstance(exc.exc, ModuleNotFoundError) else ""
            error(str(exc) + hint)
            summary = runner.metrics.summary()
            summary["error"] = {"stage": exc.stage, "message": str(exc)}
            rc = 1
    systemd.stopping()
    systemd.close()
    status.done()
    if rc == 0 and runner.source_ended and args.duration is not None and summary is not None:
        src = cfg.graph.source
        print(f"arborseg: note: the source '{src}' ended after {summary['stages'][src]['frames']} frames, "
              f"{summary['elapsed_s']:.1f} s, before --duration {args.duration:g} s"
              + (f" (a finite replay: --set {src}.loop=true repeats it)" if hasattr(cfg.spec(src).config, "loop") else ""),
              file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=2))
    elif not args.quiet and summary is not None:
        print(format_table(summary))
    return rc
