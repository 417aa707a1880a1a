"""`arborseg hha`: depth PNG(s) -> HHA PNG(s) (R = disparity/depth, G = height, B = angle).

Single frame:  arborseg hha DEPTH.png [--raw RAW.png] --depth-scale S (--intrinsics F.json | --fx --fy --cx --cy)
               [--pixel-origin 0|1] [--gravity gx,gy,gz] [--encoding gupta|normalized|ha] --out HHA.png
Batch:         arborseg hha DIR --out OUTDIR [...]   DIR is a recording (meta.json: scale, intrinsics and
               per-frame gravity come from it) or a folder of 16-bit depth PNGs (--raw-dir for masks).
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from ..atomic import atomic_write
from ..progress import Progress
from ..readfile import read_bytes


def register(sub) -> None:
    p = sub.add_parser("hha", help="encode depth PNGs as HHA / HA images (single frame or batch)",
                       description=__doc__.split("\n", 1)[1], formatter_class=_raw_formatter())
    p.add_argument("input", help="16-bit depth PNG, a folder of them, or a recording directory")
    p.add_argument("--out", required=True, help="output PNG (single) or folder (batch)")
    p.add_argument("--raw", help="raw depth PNG whose zeros mark missing pixels (the reference's mask)")
    p.add_argument("--raw-dir", help="batch: folder of raw depth PNGs with the same names")
    p.add_argument("--depth-scale", type=float, help="PNG units per metre (1000 = mm, 10000 = 0.1 mm)")
    p.add_argument("--intrinsics", help="JSON with fx, fy, cx, cy (and pixel_origin), or entries of those by name")
    for k in ("fx", "fy", "cx", "cy"):
        p.add_argument(f"--{k}", type=float)
    p.add_argument("--pixel-origin", type=int, choices=(0, 1), help="1 if cx, cy count the first pixel as 1 (MATLAB)")
    p.add_argument("--gravity", help="gx,gy,gz in the camera frame, pointing down (default: estimated)")
    p.add_argument("--camera-height", type=float, help="metres above the ground (default: lowest-point rule)")
    p.add_argument("--encoding", default="gupta", choices=("gupta", "normalized", "ha"))
    p.add_argument("--ranges", help="JSON with the normalized/ha training ranges (HhaRanges)")
    p.add_argument("--jobs", type=int, default=0, help="batch worker processes (default: all cores)")
    p.set_defaults(func=main)


def _raw_formatter():
    import argparse

    return argparse.RawDescriptionHelpFormatter


class UsageError(ValueError):
    pass


def _usage(option: str):
    """A UsageError whose message starts with the option the bad file was given to."""
    return lambda message: UsageError(f"{option} {message}")


def _intrinsics(args, width: int, height: int):
    from ..frame import Intrinsics

    if args.intrinsics:
        p = Path(args.intrinsics)
        data = read_bytes(p, _usage("--intrinsics"), missing="file not found", what="the intrinsics")
        try:
            d = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise UsageError(f"--intrinsics {p}: not JSON ({getattr(exc, 'msg', None) or exc.reason})") from None
        if not isinstance(d, dict):
            raise UsageError(f"--intrinsics {p}: expected a JSON object of fx, fy, cx, cy (or of named cameras)")
        if "fx" not in d:  # a file of named cameras: take the one of this image size
            cams = [v for v in d.values() if isinstance(v, dict) and "fx" in v]
            match = [c for c in cams if c.get("width") == width and c.get("height") == height]
            if len(match) != 1 and len(cams) != 1:
                raise UsageError(f"--intrinsics {p}: no single entry for a {width}x{height} image "
                                 f"(entries: {', '.join(k for k, v in d.items() if isinstance(v, dict))})")
            d = match[0] if len(match) == 1 else cams[0]
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise UsageError(f"--intrinsics {p}: missing key(s) {', '.join(missing)}")
        origin = int(d.get("pixel_origin", 0)) if args.pixel_origin is None else args.pixel_origin
        fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
    else:
        vals = [getattr(args, k) for k in ("fx", "fy", "cx", "cy")]
        if any(v is None for v in vals):
            raise UsageError("give --intrinsics FILE.json or all of --fx --fy --cx --cy")
        fx, fy, cx, cy = vals
        origin = args.pixel_origin or 0
    return Intrinsics(fx, fy, cx - origin, cy - origin, width, height)


def _gravity(text):
    if text is None:
        return None
    try:
        g = [float(x) for x in text.split(",")]
    except ValueError:
        g = []
    if len(g) != 3:
        raise UsageError(f"--gravity: expected gx,gy,gz, got {text!r}")
    return g


def _ranges(path):
    if not path:
        return None
    from ..depth.hha import HhaRanges

    data = read_bytes(path, _usage("--ranges"), missing="file not found", what="the ranges")
    try:
        d = json.loads(data)
        if not isinstance(d, dict):
            raise ValueError("expected a JSON object of range keys (depth_min, depth_max, ...)")
        return HhaRanges.from_dict(d)
    except (ValueError, TypeError) as exc:
        raise UsageError(f"--ranges {path}: {exc}") from None


def _read16(path: Path, what: str):
    from ..recording.codec import decode_png

    data = read_bytes(path, UsageError, missing=f"{what} file not found", what=f"the {what}")
    return decode_png(data, str(path), kind="depth16")


def _write(path: Path, img) -> None:
    from ..recording.codec import encode_png

    path.parent.mkdir(parents=True, exist_ok=True)
    if img.shape[2] == 2:  # HA: 2 channels; store as RGB with B = 0 so every viewer reads it
        import numpy as np

        img = np.concatenate([img, np.zeros(img.shape[:2] + (1,), img.dtype)], axis=2)
    atomic_write(path, encode_png(img))


def _check_scale(scale: float) -> None:
    import math

    if not (math.isfinite(scale) and scale > 0):
        raise UsageError(f"--depth-scale: PNG units per metre must be > 0 (1000 = mm), got {scale:g}")


def convert_one(job: dict) -> str:
    """Worker: one depth PNG -> one HHA PNG. Returns '' or an error message naming the file."""
    import numpy as np

    from ..depth.hha import compute_hha

    try:
        raw16 = _read16(Path(job["depth"]), "depth")
        h, w = raw16.shape
        intr = job["intrinsics"] or _intrinsics(job["args"], w, h)
        if intr.shape != raw16.shape:
            raise UsageError(f"{job['depth']}: image is {w}x{h}, intrinsics are for {intr.width}x{intr.height}")
        depth = raw16.astype(np.float64) / job["scale"]
        depth[raw16 == 0] = np.nan
        missing = None
        if job.get("raw"):
            raw = _read16(Path(job["raw"]), "raw depth")
            if raw.shape != raw16.shape:
                raise UsageError(f"{job['raw']}: raw depth is {raw.shape[1]}x{raw.shape[0]}, depth is {w}x{h}")
            missing = raw == 0
        res = compute_hha(depth, intr, encoding=job["encoding"], gravity=job["gravity"],
                          camera_height=job["camera_height"], ranges=job["ranges"], missing=missing)
        _write(Path(job["out"]), res.image)
        return ""
    except (ValueError, OSError) as exc:
        return str(exc)


def _jobs(args) -> list[dict]:
    src = Path(args.input)
    common = dict(encoding=args.encoding, gravity=_gravity(args.gravity), camera_height=args.camera_height,
                  ranges=_ranges(args.ranges), args=args, intrinsics=None)
    if src.is_file():
        if args.depth_scale is None:
            raise UsageError("--depth-scale is required for a PNG (units per metre: 1000 = mm)")
        _check_scale(args.depth_scale)
        return [dict(common, depth=str(src), raw=args.raw, out=args.out, scale=args.depth_scale)]
    if not src.is_dir():
        raise UsageError(f"{src}: no such file or directory")
    out = Path(args.out)
    if (src / "meta.json").exists():
        from ..recording import RecordingReader

        rec = RecordingReader(src)
        jobs = []
        for e in rec.entries:
            g = common["gravity"] if common["gravity"] is not None else e.get("gravity")
            ch = args.camera_height if args.camera_height is not None else e.get("camera_height")
            jobs.append(dict(common, depth=str(src / e["depth"]), raw=None, out=str(out / Path(e["depth"]).name),
                             scale=rec.depth_scale, intrinsics=rec.intrinsics, gravity=g, camera_height=ch))
        return jobs
    if args.depth_scale is None:
        raise UsageError("--depth-scale is required for a folder of PNGs (units per metre: 1000 = mm)")
    _check_scale(args.depth_scale)
    files = sorted(src.glob("*.png"))
    if not files:
        raise UsageError(f"{src}: no .png files")
    raw_dir = Path(args.raw_dir) if args.raw_dir else None
    return [dict(common, depth=str(f), raw=str(raw_dir / f.name) if raw_dir else None, out=str(out / f.name),
                 scale=args.depth_scale) for f in files]


def main(args) -> int:
    try:
        jobs = _jobs(args)
        if len(jobs) > 1 or Path(args.input).is_dir():
            return _batch(jobs, args)
        err = convert_one(jobs[0])
    except ValueError as exc:
        err = str(exc)
    if err:
        print(f"arborseg: error: {err}", file=sys.stderr)
        return 2
    return 0


def _batch(jobs: list[dict], args) -> int:
    from concurrent.futures import ProcessPoolExecutor

    n = args.jobs or os.cpu_count() or 1
    prog = Progress(len(jobs), label="hha", enabled=sys.stderr.isatty())
    errors = []
    for j in jobs:
        j["args"] = _PicklableArgs(args)
    if n == 1:
        results = (convert_one(j) for j in jobs)
        for j, err in zip(jobs, results):
            if err:
                errors.append(err)
            prog.update()
    else:
        with ProcessPoolExecutor(max_workers=n, initializer=_worker_init) as ex:
            for err in ex.map(convert_one, jobs, chunksize=1):
                if err:
                    errors.append(err)
                prog.update()
    prog.close()
    for e in errors[:10]:
        print(f"arborseg: error: {e}", file=sys.stderr)
    print(f"{len(jobs) - len(errors)} of {len(jobs)} frames written to {args.out}", file=sys.stderr)
    return 1 if errors else 0


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)  # one process per core; no oversubscription


class _PicklableArgs:
    """The argparse fields a worker needs (argparse.Namespace with a func does not pickle)."""

    def __init__(self, a) -> None:
        for k in ("fx", "fy", "cx", "cy", "pixel_origin", "intrinsics"):
            setattr(self, k, getattr(a, k))
