"""The cleanup steps written straightforwardly (numpy neighbour shifts, per-pixel loops over
offsets): the baseline of `arborseg bench cleanup` and a second opinion for the tests."""
from __future__ import annotations

import numpy as np

import cv2

from ..cleanup import CleanupConfig, invalidate


def _shifts(d: np.ndarray, r: int, fill: float):
    p = np.pad(d, r, mode="constant", constant_values=fill)
    h, w = d.shape
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            yield p[r + dy:r + dy + h, r + dx:r + dx + w]


def clean_depth_baseline(depth_m: np.ndarray, cfg: CleanupConfig) -> np.ndarray:
    d = invalidate(depth_m, cfg.min_m, cfg.max_m)
    if cfg.flying:
        valid = np.isfinite(d)
        thr = np.float32(cfg.flying_abs_m) + np.float32(cfg.flying_rel) * d
        nearer = np.zeros(d.shape, bool)
        farther = np.zeros(d.shape, bool)
        for s in _shifts(d, 1, np.nan):
            with np.errstate(invalid="ignore"):
                nearer |= d - s > thr
                farther |= s - d > thr
        d = np.where(valid & nearer & farther, np.float32(np.nan), d)
    if cfg.median_size:
        r = cfg.median_size // 2
        z = np.nan_to_num(d, nan=0.0)
        p = np.pad(z, r, mode="edge")
        h, w = z.shape
        stack = np.stack([p[r + dy:r + dy + h, r + dx:r + dx + w] for dy in range(-r, r + 1) for dx in range(-r, r + 1)])
        m = np.median(stack, axis=0).astype(np.float32)
        m[m <= 0] = np.nan
        d = m
    if cfg.hole_max_px:
        d = fill_small_holes_baseline(d, cfg.hole_max_px, cfg.hole_radius, cfg.hole_rel)
    return d


def fill_small_holes_baseline(d: np.ndarray, max_px: int, radius: int, rel: float) -> np.ndarray:
    """Small holes filled with whole-frame window filters: every pixel's window sum, count, max
    and min of the valid depths, then the fill rule where the hole is small."""
    invalid = ~np.isfinite(d)
    out = d.copy()
    if max_px <= 0 or not invalid.any() or invalid.all():
        return out
    n, lab, stats, _ = cv2.connectedComponentsWithStats(invalid.view(np.uint8), connectivity=4)
    small = (stats[lab, cv2.CC_STAT_AREA] <= max_px) & invalid
    z = np.where(invalid, np.float32(0), d)
    s = np.zeros(d.shape, np.float64)
    c = np.zeros(d.shape, np.float64)
    hi = np.zeros(d.shape, np.float32)
    lo = np.full(d.shape, np.inf, np.float32)
    for win in _shifts(z, radius, 0.0):
        s += win
        c += win > 0
        np.maximum(hi, win, out=hi)
        np.minimum(lo, np.where(win > 0, win, np.float32(np.inf)), out=lo)
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = small & (c > 0.5) & (hi <= lo * np.float32(1 + rel))
    out[ok] = s[ok].astype(np.float32) / c[ok].astype(np.float32)
    return out
