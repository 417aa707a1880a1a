"""The cleanup steps written straightforwardly (numpy neighbour shifts, per-pixel loops over
offsets): the baseline of `arborseg bench cleanup` and a second opinion for the tests."""
from __future__ import annotations

import numpy as np

from ..cleanup import CleanupConfig, fill_small_holes, invalidate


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
        d = fill_small_holes(d, cfg.hole_max_px, cfg.hole_radius, cfg.hole_rel)
    return d
