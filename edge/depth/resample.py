"""Nearest-neighbour resampling of depth with the intrinsics that stay exact for it.

The network sees HHA at its input size (256x212 for the default model): computing HHA at
that size from decimated depth costs a quarter of doing it at 512x424 and then throwing
three pixels in four away, and it matches training, where HHA was computed on frames
rendered at that size (same 7x7 window in angle, not half of it).

Decimation samples full-size pixels, never averages: a mean across a depth edge
invents a surface. Sample k of the small image is full-size pixel
floor((k + 0.5) * W / w), the full-size pixel whose centre is nearest to the small
pixel's centre. For an integer ratio that is an affine map u = a*k + b, and the small
camera is exactly fx' = fx / a, cx' = (cx - b) / a: each small pixel's ray is its
full-size pixel's ray. For other ratios the map is affine only on average; the
intrinsics of the best-fitting line are off by at most half a full-size pixel.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..frame import Intrinsics


def sample_index(small: int, full: int) -> np.ndarray:
    """Full-size index sampled for each of ``small`` positions (centre-aligned nearest)."""
    k = np.arange(small, dtype=np.float64)
    return np.minimum(np.floor((k + 0.5) * (full / small)).astype(np.intp), full - 1)


def _affine(idx: np.ndarray) -> tuple[float, float]:
    """(a, b) of the least-squares line idx ~ a*k + b (exact for an integer ratio)."""
    if idx.size == 1:
        return 1.0, float(idx[0])
    a, b = np.polyfit(np.arange(idx.size, dtype=np.float64), idx.astype(np.float64), 1)
    return float(a), float(b)


def decimate(depth: np.ndarray, intrinsics: Intrinsics, width: int, height: int) -> tuple[np.ndarray, Intrinsics]:
    """Depth sampled to ``width`` x ``height`` (nearest, no averaging) and its intrinsics."""
    h, w = depth.shape[:2]
    if (h, w) != intrinsics.shape:
        raise ValueError(f"depth is {h}x{w} (HxW) but the intrinsics say {intrinsics.height}x{intrinsics.width}")
    if not (0 < width <= w and 0 < height <= h):
        raise ValueError(f"decimate: {width}x{height} must be within 1x1 .. {w}x{h} (the frame)")
    cols, rows = sample_index(width, w), sample_index(height, h)
    ax, bx = _affine(cols)
    ay, by = _affine(rows)
    small = np.ascontiguousarray(depth[np.ix_(rows, cols)])
    intr = Intrinsics(fx=intrinsics.fx / ax, fy=intrinsics.fy / ay, cx=(intrinsics.cx - bx) / ax,
                      cy=(intrinsics.cy - by) / ay, width=int(width), height=int(height))
    return small, intr


def upsample_nearest(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Back to frame size by pixel replication (cv2 nearest: an integer-ratio nearest
    downsample of the result gives ``img`` back, which is what the infer stage does)."""
    if img.shape[1] == width and img.shape[0] == height:
        return img
    out = cv2.resize(np.ascontiguousarray(img), (width, height), interpolation=cv2.INTER_NEAREST)
    return out.reshape((height, width) + img.shape[2:])
