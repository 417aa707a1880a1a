"""Training-time augmentation on numpy arrays: flip, scale (with crop/pad back), colour jitter.

All randomness comes from the ``rng`` passed in, so a sample's augmentation is a function
of (seed, epoch, index) and resuming a run replays it exactly.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

VOID = 255


@dataclass
class AugmentConfig:
    flip: bool = True
    scale_min: float = 0.75
    scale_max: float = 1.25
    #: colour jitter: brightness, contrast and saturation factors are drawn from [1-j, 1+j]
    jitter: float = 0.2
    enabled: bool = True

    def validate(self) -> None:
        if not 0 < self.scale_min <= self.scale_max:
            raise ValueError(f"scale_min: need 0 < scale_min <= scale_max, got {self.scale_min}, {self.scale_max}")
        if not 0 <= self.jitter < 1:
            raise ValueError(f"jitter: expected 0 <= jitter < 1, got {self.jitter}")


def flip(rgb, enc, labels):
    return rgb[:, ::-1], enc[:, ::-1], labels[:, ::-1]


def scale_crop(rgb, enc, labels, s: float, rng: np.random.Generator):
    """Resize by ``s`` (rgb bilinear; depth encoding and labels nearest) and crop or pad back
    to the original size at a random offset; padding is 0 for images and VOID for labels."""
    h, w = labels.shape
    nh, nw = max(1, int(round(h * s))), max(1, int(round(w * s)))
    r = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR)
    e = cv2.resize(enc, (nw, nh), interpolation=cv2.INTER_NEAREST).reshape(nh, nw, -1)
    lab = cv2.resize(labels, (nw, nh), interpolation=cv2.INTER_NEAREST)
    out_r = np.zeros_like(rgb)
    out_e = np.zeros((h, w, enc.shape[2]), enc.dtype)
    out_l = np.full_like(labels, VOID)
    # source window (if larger) and destination window (if smaller)
    sy = int(rng.integers(0, nh - h + 1)) if nh > h else 0
    sx = int(rng.integers(0, nw - w + 1)) if nw > w else 0
    dy = int(rng.integers(0, h - nh + 1)) if nh < h else 0
    dx = int(rng.integers(0, w - nw + 1)) if nw < w else 0
    ch, cw = min(h, nh), min(w, nw)
    out_r[dy:dy + ch, dx:dx + cw] = r[sy:sy + ch, sx:sx + cw]
    out_e[dy:dy + ch, dx:dx + cw] = e[sy:sy + ch, sx:sx + cw]
    out_l[dy:dy + ch, dx:dx + cw] = lab[sy:sy + ch, sx:sx + cw]
    return out_r, out_e, out_l


def color_jitter(rgb: np.ndarray, brightness: float, contrast: float, saturation: float) -> np.ndarray:
    x = rgb.astype(np.float32)
    x = x * brightness
    mean = x.mean()
    x = (x - mean) * contrast + mean
    grey = x.mean(axis=2, keepdims=True)
    x = (x - grey) * saturation + grey
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def augment(rgb, enc, labels, cfg: AugmentConfig, rng: np.random.Generator):
    if not cfg.enabled:
        return rgb, enc, labels
    if cfg.flip and rng.random() < 0.5:
        rgb, enc, labels = flip(rgb, enc, labels)
    if cfg.scale_max != 1.0 or cfg.scale_min != 1.0:
        rgb, enc, labels = scale_crop(rgb, enc, labels, float(rng.uniform(cfg.scale_min, cfg.scale_max)), rng)
    if cfg.jitter > 0:
        b, c, s = rng.uniform(1 - cfg.jitter, 1 + cfg.jitter, 3)
        rgb = color_jitter(rgb, b, c, s)
    return np.ascontiguousarray(rgb), np.ascontiguousarray(enc), np.ascontiguousarray(labels)
