"""`arborseg bench png`: the PNG encoding of recordings and zenoh payloads on a recording's frames.

Each kind of image (colour, depth, labels) is encoded with the shipped settings
(edge.recording.codec.encode_png: one fixed row filter per kind, libdeflate) and two baselines at
the same compression level: libpng's defaults (the per-row search over all five filters, zlib's
default strategy; the ratios are against it) and libpng with one fixed filter per kind (colour
Sub, labels Up, depth Paeth) and zlib's run-length strategy. All in the same process, one thread,
interleaved frame by frame; CPU medians per frame and mean bytes, with their ratios.
"""
from __future__ import annotations

import numpy as np

from . import stats

KINDS = ("rgb", "depth", "labels")


def add_arguments(p) -> None:
    p.add_argument("--data", default="data/demo", help="a recording (default data/demo, the bundled one)")
    p.add_argument("--frames", type=int, default=24, help="frames, evenly spread over the recording (default 24)")
    p.add_argument("--repeat", type=int, default=5, help="encodes of each frame per setting (default 5)")
    p.add_argument("--level", type=int, default=1, help="compression level 0-9 (default 1, the shipped one)")


def _libpng_defaults(img: np.ndarray, level: int) -> bytes:
    import cv2

    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:
        raise ValueError(f"PNG encoding failed for {img.dtype} {img.shape}")
    return buf.tobytes()


def _libpng_one_filter_rle(img: np.ndarray, level: int) -> bytes:
    import cv2

    if img.ndim == 3:
        img, filt = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR), cv2.IMWRITE_PNG_FILTER_SUB
    else:
        filt = cv2.IMWRITE_PNG_FILTER_UP if img.dtype == np.uint8 else cv2.IMWRITE_PNG_FILTER_PAETH
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [
        cv2.IMWRITE_PNG_COMPRESSION, int(level), cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
        cv2.IMWRITE_PNG_FILTER, filt])
    if not ok:
        raise ValueError(f"PNG encoding failed for {img.dtype} {img.shape}")
    return buf.tobytes()


def _images(data: str, count: int) -> dict[str, list[np.ndarray]]:
    from ..recording import RecordingReader
    from ..recording.codec import depth_to_png16

    reader = RecordingReader(data)
    if len(reader) == 0:
        raise ValueError(f"--data: {data}: the recording holds no frames")
    if count < 1:
        raise ValueError(f"--frames: expected >= 1, got {count}")
    out: dict[str, list[np.ndarray]] = {k: [] for k in KINDS}
    for i in np.unique(np.linspace(0, len(reader) - 1, min(count, len(reader))).round().astype(int)):
        frame = reader.load(int(i)).frame
        out["rgb"].append(frame.rgb)
        out["depth"].append(depth_to_png16(frame.depth, reader.depth_scale))
        if frame.gt_labels is not None:
            out["labels"].append(np.asarray(frame.gt_labels, np.uint8))
    return {k: v for k, v in out.items() if v}


def run(args) -> dict:
    import time

    import cv2

    from ..recording.codec import encode_png

    if args.repeat < 1:
        raise ValueError(f"--repeat: expected >= 1, got {args.repeat}")
    if not 0 <= args.level <= 9:
        raise ValueError(f"--level: expected 0..9, got {args.level}")
    cv2.setNumThreads(1)
    images = _images(args.data, args.frames)
    settings = {"shipped": lambda img: encode_png(img, args.level),
                "libpng_defaults": lambda img: _libpng_defaults(img, args.level),
                "libpng_one_filter_rle": lambda img: _libpng_one_filter_rle(img, args.level)}
    kinds: dict[str, dict] = {}
    for kind, imgs in images.items():
        cpu = {name: [] for name in settings}
        size = {name: [] for name in settings}
        for img in imgs:
            for name, enc in settings.items():  # interleaved: a slow minute of the host hits both
                enc(img)
                t = time.thread_time_ns()
                for _ in range(args.repeat):
                    data = enc(img)
                cpu[name].append((time.thread_time_ns() - t) / 1e6 / args.repeat)
                size[name].append(len(data))
        med = {n: float(np.median(v)) for n, v in cpu.items()}
        mean = {n: float(np.mean(v)) for n, v in size.items()}
        kinds[kind] = {
            "frames": len(imgs), "shape": list(imgs[0].shape), "dtype": str(imgs[0].dtype),
            "cpu_median_ms": med, "bytes_mean": mean,
            "time_ratio": med["shipped"] / med["libpng_defaults"],
            "size_ratio": mean["shipped"] / mean["libpng_defaults"],
            "time_ratio_one_filter_rle": med["shipped"] / med["libpng_one_filter_rle"],
            "size_ratio_one_filter_rle": mean["shipped"] / mean["libpng_one_filter_rle"],
        }
    per_frame = [sum(kinds[k]["cpu_median_ms"]["shipped"] for k in kinds)]
    return stats("png", per_frame, data=args.data, level=args.level, repeat=args.repeat, kinds=kinds,
                 note="median_ms: the shipped settings' CPU for one frame's images (every kind here, summed)",
                 baseline_frame_ms=sum(kinds[k]["cpu_median_ms"]["libpng_defaults"] for k in kinds))
