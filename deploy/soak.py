#!/usr/bin/env python3
"""Soak test (not part of CI): replay at full speed through `arborseg run` for N minutes and watch
the process for leaks.

    python deploy/soak.py                       # 10 minutes, data/demo looped -> null sink
    python deploy/soak.py --minutes 2 --bundle models/default   # with the inference stage
    python deploy/soak.py --default-graph --minutes 30          # the shipped graph, as make demo runs it
    nice -n 10 python deploy/soak.py --json     # one JSON object on stdout

The run is `arborseg run --set recorded.loop=true --set recorded.rate=fast --duration S`. Every
--interval seconds the script samples the child's resident memory (VmRSS) and its open file
descriptors (/proc/PID/fd). Growth is measured from the end of the warm-up (the latency windows
and allocator pools are full by then) to the last samples: RSS as the median of three samples,
fds as the fewest of three (a frame's file open at the instant of a sample is not a leak). It passes when memory
grows by less than --max-growth percent and the fd count does not grow.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def open_fds(pid: int) -> int | None:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


def threads(pid: int) -> int | None:
    try:
        return len(os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return None


def _free_port(kind: int) -> int:
    import socket

    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def command(args) -> list[str]:
    if args.default_graph:
        import socket

        # edge/default.toml unchanged but for its outputs: a temporary folder, free loopback ports
        return [sys.executable, "-m", "edge.cli.main", "run", "--json", "--duration", str(args.minutes * 60),
                "--set", "synthetic.loop=true", "--out", args.out,
                "--set", f'zenoh.listen=["tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"]',
                "--set", f'mavlink.url="udpout:127.0.0.1:{_free_port(socket.SOCK_DGRAM)}"']
    cmd = [sys.executable, "-m", "edge.cli.main", "run", "--json", "--duration", str(args.minutes * 60),
           "--set", f"recorded.path={json.dumps(str(Path(args.recording).resolve()))}",
           "--set", "recorded.loop=true", "--set", "recorded.rate=fast", "--set", 'graph.sinks=["null"]']
    if args.bundle:
        cmd += ["--set", 'graph.stages=["infer"]', "--set", f"infer.bundle={json.dumps(str(Path(args.bundle).resolve()))}",
                "--set", f"infer.threads={args.threads}"]
    return cmd


def growth(samples: list[tuple[float, int, int, int]], warmup_s: float) -> dict:
    """Memory and fd growth from the median of the first three samples after warm-up to the median
    of the last three (frames in flight make single samples jitter by a few MB)."""
    after = [s for s in samples if s[0] >= warmup_s] or samples[-3:]
    head, tail = after[:3], after[-3:]
    base_t = head[0][0]
    base_rss = statistics.median(s[1] for s in head)
    # the fewest fds in a window: a file open for a frame at the instant of a sample is no leak
    base_fds = min(s[2] for s in head)
    end_rss = statistics.median(s[1] for s in tail)
    end_fds = min(s[2] for s in tail)
    return {
        "rss_start_mb": base_rss / 1024, "rss_end_mb": end_rss / 1024, "rss_max_mb": max(s[1] for s in samples) / 1024,
        "memory_growth_pct": 100.0 * (end_rss - base_rss) / base_rss,
        "fds_start": base_fds, "fds_end": end_fds, "fd_growth": end_fds - base_fds,
        "threads_end": tail[-1][3], "baseline_at_s": base_t,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=10.0, help="length of the replay (default 10)")
    p.add_argument("--recording", default=str(ROOT / "data" / "demo"), help="recording to loop (default data/demo)")
    p.add_argument("--bundle", help="model bundle: add the inference stage to the graph")
    p.add_argument("--default-graph", action="store_true",
                   help="soak the shipped graph (edge/default.toml, synthetic replay looped at 30 Hz, every sink) "
                        "instead of replay -> null")
    p.add_argument("--threads", type=int, default=2, help="infer.threads (default 2)")
    p.add_argument("--interval", type=float, default=5.0, help="seconds between samples (default 5)")
    p.add_argument("--warmup", type=float, default=60.0, help="seconds before the memory baseline is taken (default 60)")
    p.add_argument("--max-growth", type=float, default=5.0, help="memory growth limit in percent (default 5)")
    p.add_argument("--json", action="store_true", help="print one JSON object (and the progress on stderr)")
    p.add_argument("--samples", metavar="CSV", help="also write every sample (t_s, rss_kb, fds, threads) to this file")
    args = p.parse_args(argv)
    if args.minutes <= 0 or args.interval <= 0:
        p.error("--minutes and --interval must be > 0")
    warmup = min(args.warmup, args.minutes * 60 / 3)
    import tempfile

    tmp = tempfile.TemporaryDirectory(prefix="arborseg-soak-")
    args.out = tmp.name

    proc = subprocess.Popen(command(args), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    samples: list[tuple[float, int, int, int]] = []
    total = args.minutes * 60
    try:
        while proc.poll() is None:
            time.sleep(args.interval)
            t = time.monotonic() - t0
            r, f, th = rss_kb(proc.pid), open_fds(proc.pid), threads(proc.pid)
            if r is None or f is None:
                break  # exited between poll and sample
            samples.append((t, r, f, th or 0))
            done = min(1.0, t / total)
            bar = "#" * int(30 * done)
            sys.stderr.write(f"\r[{bar:<30}] {t:6.0f}/{total:.0f} s  rss {r / 1024:7.1f} MB  fds {f:3d}  threads {th}")
            sys.stderr.flush()
        stdout, stderr = proc.communicate(timeout=60 + total * 0.1)
    except KeyboardInterrupt:
        proc.terminate()
        stdout, stderr = proc.communicate(timeout=30)
    sys.stderr.write("\n")
    if proc.returncode != 0:
        print(f"soak: arborseg run failed ({proc.returncode}):\n{stderr}", file=sys.stderr)
        return 2
    if len(samples) < 3:
        print("soak: too few samples; run longer or sample more often (--interval)", file=sys.stderr)
        return 2
    if args.samples:
        Path(args.samples).write_text("t_s,rss_kb,fds,threads\n" + "".join(f"{t:.1f},{r},{f},{th}\n" for t, r, f, th in samples))
    summary = json.loads(stdout)
    tmp.cleanup()
    graph = ("shipped (edge/default.toml): synthetic(loop, realtime) -> cleanup -> hha -> infer -> zenoh, mavlink, "
             "overlay, recorder" if args.default_graph else "recorded(loop) -> " + ("infer -> " if args.bundle else "") + "null")
    result = {"name": "soak", "minutes": args.minutes, "graph": graph,
              "frames": summary["frames"], "fps": summary["fps"], "samples": len(samples),
              **growth(samples, warmup)}
    result["pass"] = result["memory_growth_pct"] < args.max_growth and result["fd_growth"] <= 0
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"soak {args.minutes:g} min: {result['frames']} frames at {result['fps']:.1f} fps; "
              f"RSS {result['rss_start_mb']:.1f} -> {result['rss_end_mb']:.1f} MB ({result['memory_growth_pct']:+.2f} %), "
              f"fds {result['fds_start']} -> {result['fds_end']}: {'PASS' if result['pass'] else 'FAIL'}")
    return 0 if result["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
