"""Pictures for people: the label overlay, panel captions and the class legend (pure numpy + cv2)."""
from __future__ import annotations

import cv2
import numpy as np

from .classes import ClassTable

CAPTION_PX = 16
LEGEND_ROW_PX = 16
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_SCALE = 0.4
_SWATCH = 10
_PAD = 3
_INK = (255, 255, 255)
_PAPER = (32, 32, 32)


def overlay(rgb: np.ndarray, labels: np.ndarray, table: ClassTable, alpha: float = 0.5) -> np.ndarray:
    """RGB image with the class colours blended in at ``alpha`` (void pixels keep the image)."""
    if rgb.shape[:2] != labels.shape:
        raise ValueError(f"overlay: rgb is {rgb.shape[:2]} but labels are {labels.shape} (HxW must match)")
    rgb = np.ascontiguousarray(rgb)
    mixed = cv2.addWeighted(rgb, 1.0 - alpha, table.colorize(labels), alpha, 0.0)  # uint8, rounded, saturated
    void = labels >= len(table.names)
    if void.any():  # a model's labels never are; ground truth may be
        np.copyto(mixed, rgb, where=void[..., None])
    return mixed


def captioned(panel: np.ndarray, text: str) -> np.ndarray:
    """The RGB panel under a dark bar that names it."""
    bar = np.empty((CAPTION_PX, panel.shape[1], 3), np.uint8)
    bar[:] = _PAPER
    cv2.putText(bar, text, (_PAD, CAPTION_PX - 4), _FONT, _SCALE, _INK, 1, cv2.LINE_AA)
    return np.concatenate([bar, panel], axis=0)


def legend_layout(table: ClassTable, width: int) -> list[tuple[int, int, int]]:
    """(class id, x, row) of each legend entry: swatch + name, left to right, wrapping at ``width``."""
    out, x, row = [], _PAD, 0
    for cid, name in enumerate(table.names):
        (tw, _), _ = cv2.getTextSize(name, _FONT, _SCALE, 1)
        entry = _SWATCH + _PAD + tw + 3 * _PAD
        if x > _PAD and x + entry > width:
            x, row = _PAD, row + 1
        out.append((cid, x, row))
        x += entry
    return out


def legend(table: ClassTable, width: int) -> np.ndarray:
    """A strip ``width`` wide naming each class beside a swatch of its palette colour."""
    layout = legend_layout(table, width)
    rows = 1 + max(r for _, _, r in layout)
    strip = np.empty((rows * LEGEND_ROW_PX, width, 3), np.uint8)
    strip[:] = _PAPER
    for cid, x, row in layout:
        y0 = row * LEGEND_ROW_PX + (LEGEND_ROW_PX - _SWATCH) // 2
        strip[y0:y0 + _SWATCH, x:x + _SWATCH] = table.palette[cid]
        cv2.putText(strip, table.names[cid], (x + _SWATCH + _PAD, row * LEGEND_ROW_PX + LEGEND_ROW_PX - 4),
                    _FONT, _SCALE, _INK, 1, cv2.LINE_AA)
    return strip
