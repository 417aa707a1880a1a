"""Pure numpy: what the publisher derives from a frame before it encodes anything."""
from __future__ import annotations

import numpy as np

from ..classes import ClassTable

#: masked_depth is uint16 millimetres: 1 unit = 1/1000 m, 0 = invalid or removed
DEPTH_SCALE = 1000.0
#: the leaf id of the six-class table; other tables pass their own (ClassTable.index("leaf"))
SIX_LEAF = 5


def masked_depth_mm(depth_m: np.ndarray, labels: np.ndarray, remove: tuple[int, ...] = (SIX_LEAF,)) -> np.ndarray:
    """Depth in uint16 millimetres with the pixels of the ``remove`` classes set to 0.

    Invalid depth (NaN, <= 0, beyond 65.535 m) is 0 too: downstream mapping treats 0 as
    "no measurement", which is what a leaf pixel should be for it (leaves move and break
    reconstruction; the paper's motivation).
    """
    if depth_m.shape != labels.shape:
        raise ValueError(f"masked_depth: depth is {depth_m.shape} but labels are {labels.shape} (HxW must match)")
    d = np.multiply(depth_m, DEPTH_SCALE, dtype=np.float64)
    keep = (d > 0) & (d < 65535.5)  # False for NaN too
    for c in remove:
        keep &= labels != c
    np.rint(d, out=d)
    with np.errstate(invalid="ignore"):  # NaN / out-of-range casts are zeroed by ``keep`` just below
        out = d.astype(np.uint16)
    out *= keep  # whole-array passes: ~10x faster than gathering the kept pixels
    return out


def class_fractions(labels: np.ndarray, table: ClassTable) -> dict[str, float]:
    """Fraction of all pixels per class name; void and unknown ids count in no class."""
    counts = np.bincount(labels.reshape(-1), minlength=256)
    total = labels.size or 1
    return {name: float(counts[i]) / total for i, name in enumerate(table.names)}
