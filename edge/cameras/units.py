"""Depth units: sensors give millimetres (uint16 or float32) with 0 = no measurement."""
from __future__ import annotations

import numpy as np


def depth_mm_to_m(mm: np.ndarray, min_m: float = 0.0, max_m: float = float("inf")) -> np.ndarray:
    """float32 metres, NaN where invalid (0, non-finite, or outside [min_m, max_m])."""
    a = np.asarray(mm)
    if a.ndim != 2 or not (a.dtype == np.uint16 or a.dtype == np.float32):
        raise ValueError(f"depth: expected a 2-D uint16 or float32 millimetre image, got {a.dtype} {a.shape}")
    m = a.astype(np.float32) * np.float32(0.001)
    bad = ~np.isfinite(m) | (m <= 0) | (m < min_m) | (m > max_m)
    m[bad] = np.nan
    return m
