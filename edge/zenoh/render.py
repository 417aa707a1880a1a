"""Pure numpy: what the publisher derives from a frame before it encodes anything."""
from __future__ import annotations

import numpy as np

from ..classes import ClassTable

#: masked_depth is uint16 millimetres: 1 unit = 1/1000 m, 0 = invalid or removed
DEPTH_SCALE = 1000.0
LEAF = 5


def masked_depth_mm(depth_m: np.ndarray, labels: np.ndarray, remove: tuple[int, ...] = (LEAF,)) -> np.ndarray:
    """Depth in uint16 millimetres with the pixels of the ``remove`` classes set to 0.

    Invalid depth (NaN, <= 0, beyond 65.535 m) is 0 too: downstream mapping treats 0 as
    "no measurement", which is what a leaf pixel should be for it (leaves move and break
    reconstruction; the paper's motivation).
    """
    if depth_m.shape != labels.shape:
        raise ValueError(f"masked_depth: depth is {depth_m.shape} but labels are {labels.shape} (HxW must match)")
    d = np.asarray(depth_m, dtype=np.float64) * DEPTH_SCALE
    valid = np.isfinite(d) & (d > 0) & (d < 65535.5)
    if remove:
        valid &= ~np.isin(labels, np.asarray(remove, np.uint8))
    out = np.zeros(d.shape, np.uint16)
    out[valid] = np.rint(d[valid]).astype(np.uint16)
    return out


def overlay(rgb: np.ndarray, labels: np.ndarray, table: ClassTable, alpha: float = 0.5) -> np.ndarray:
    """RGB image with the class colours blended in at ``alpha`` (void pixels keep the image)."""
    if rgb.shape[:2] != labels.shape:
        raise ValueError(f"overlay: rgb is {rgb.shape[:2]} but labels are {labels.shape} (HxW must match)")
    colours = table.colorize(labels).astype(np.float32)
    base = rgb.astype(np.float32)
    known = (labels < len(table.names))[..., None]
    mixed = np.where(known, (1.0 - alpha) * base + alpha * colours, base)
    return np.clip(np.rint(mixed), 0, 255).astype(np.uint8)


def class_fractions(labels: np.ndarray, table: ClassTable) -> dict[str, float]:
    """Fraction of all pixels per class name; void and unknown ids count in no class."""
    counts = np.bincount(labels.reshape(-1), minlength=256)
    total = labels.size or 1
    return {name: float(counts[i]) / total for i, name in enumerate(table.names)}
