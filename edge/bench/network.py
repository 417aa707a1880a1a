"""`arborseg bench network`: the network alone, one call per frame, bundles interleaved.

A component figure, not the main job's: the whole graph is `arborseg bench pipeline`. Each
bundle runs in an onnxruntime session made as the infer stage makes it (edge.infer.session:
default graph optimisation, fused INT8 kernels, no spinning) with ``--threads`` intra-op
threads, on its own self-test probe (a real frame's colour and HHA, normalised as the stage
normalises them). Rounds alternate the bundles call by call, so a host whose speed drifts
slows them alike; the first bundle is the baseline of every ratio. CPU is the calling thread's
plus onnxruntime's workers' (the process's CPU time over the call), so with ``--threads 1`` it
is the cost on one core.

A shared host's speed drifts by up to 2x between days, so each round also times `arborseg bench
host`'s fixed work (``host_reference``); a bundle's ``per_host_reference`` (its CPU time over the
reference's) compares runs taken on different days on one kind of CPU, where milliseconds alone
would compare the host's moods. Across instruction sets it does not carry over: the INT8 kernels and
the float reference gain differently from, say, VNNI.
"""
from __future__ import annotations

import time

import numpy as np

from . import stats


def add_arguments(p) -> None:
    p.add_argument("bundles", nargs="*", default=["models/default"], metavar="BUNDLE",
                   help="model bundles (default models/default); the first is the baseline")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1: one core)")
    p.add_argument("--repeat", type=int, default=40, help="timed calls per bundle (default 40)")


def _feeds(bundle) -> dict:
    from ..infer.bundle import BundleError
    from ..infer.selftest import feeds, load_probe

    probe = load_probe(bundle)
    if probe is None:
        raise BundleError(f"{bundle.path}: no self-test probe (probe.npz) to time the network on")
    return feeds(bundle, probe["rgb"], probe.get("depth"))


def run(args) -> dict:
    from ..cpu import describe
    from ..infer.bundle import BundleError, load_bundle
    from ..infer.session import create_session
    from .host import REFERENCE_PASSES, fixed_work

    if args.repeat < 3 or args.threads < 1:
        raise ValueError(f"--repeat: expected >= 3 and --threads >= 1, got {args.repeat} and {args.threads}")
    runs = []
    for path in args.bundles:
        try:
            b = load_bundle(path)
            sess, _ = create_session(b.onnx_path, providers=["CPUExecutionProvider"], threads=args.threads)
            runs.append((path, b, sess, _feeds(b)))
        except BundleError as exc:
            raise ValueError(str(exc)) from None
    reference = fixed_work(REFERENCE_PASSES)
    wall = [[] for _ in runs]
    cpu = [[] for _ in runs]
    reference_cpu = []
    for _ in range(3):  # first calls: allocations, kernel selection
        for _, b, sess, feeds in runs:
            sess.run([b.output_name], feeds)
        reference()
    for _ in range(args.repeat):
        for i, (_, b, sess, feeds) in enumerate(runs):
            t, c = time.perf_counter_ns(), time.process_time_ns()
            sess.run([b.output_name], feeds)
            cpu[i].append((time.process_time_ns() - c) / 1e6)
            wall[i].append((time.perf_counter_ns() - t) / 1e6)
        c = time.process_time_ns()
        reference()
        reference_cpu.append((time.process_time_ns() - c) / 1e6)
    base = float(np.median(cpu[0]))
    ref = float(np.median(reference_cpu))
    per = [{"bundle": path, "model_id": b.model_id, "input": f"{b.width}x{b.height}",
            "wall_median_ms": float(np.median(w)), "wall_p99_ms": float(np.percentile(w, 99)),
            "cpu_median_ms": float(np.median(c)), "cpu_ratio": float(np.median(c)) / base,
            "per_host_reference": float(np.median(c)) / ref}
           for (path, b, *_), w, c in zip(runs, wall, cpu)]
    return {**stats("network", wall[0], threads=args.threads, cpu=describe()), "cpu_median_ms": base,
            "host_reference": {"work": f"arborseg bench host's fixed work ({REFERENCE_PASSES} passes), one thread",
                               "cpu_median_ms": ref},
            "bundles": per}
