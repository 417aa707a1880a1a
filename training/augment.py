"""Training-time augmentation on numpy arrays: flip, scale (with crop/pad back), colour jitter,
and an optional random crop to a smaller training size.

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
    #: "WxH": train on a random WxH window of each (scaled) frame instead of the whole frame
    #: ("" = the whole frame); the network's cost falls with the pixel count, validation keeps
    #: whole frames. A window larger than the scaled frame is padded (void labels).
    crop: str = ""

    def validate(self) -> None:
        if not 0 < self.scale_min <= self.scale_max:
            raise ValueError(f"scale_min: need 0 < scale_min <= scale_max, got {self.scale_min}, {self.scale_max}")
        if not 0 <= self.jitter < 1:
            raise ValueError(f"jitter: expected 0 <= jitter < 1, got {self.jitter}")
        self.crop_size()

    def crop_size(self) -> tuple[int, int] | None:
        """(width, height) of the crop, or None for whole frames."""
        if not self.crop:
            return None
        from edge.sizes import parse_size

        return parse_size(self.crop, "crop")


def flip(rgb, enc, labels):
    return rgb[:, ::-1], enc[:, ::-1], labels[:, ::-1]


def scale_crop(rgb, enc, labels, s: float, rng: np.random.Generator, out_hw: tuple[int, int] | None = None):
    """Resize by ``s`` (rgb bilinear; depth encoding and labels nearest) and crop or pad to
    ``out_hw`` (default: the original size) at a random offset; padding is 0 for images and
    VOID for labels."""
    h, w = out_hw if out_hw is not None else labels.shape
    if s == 1.0 and labels.shape == (h, w):
        return rgb, enc, labels
    if s == 1.0:
        r, e, lab = rgb, enc, labels
        nh, nw = labels.shape
    else:
        nh, nw = max(1, int(round(labels.shape[0] * s))), max(1, int(round(labels.shape[1] * s)))
        r = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR)
        e = cv2.resize(enc, (nw, nh), interpolation=cv2.INTER_NEAREST).reshape(nh, nw, -1)
        lab = cv2.resize(labels, (nw, nh), interpolation=cv2.INTER_NEAREST)
    out_r = np.zeros((h, w, rgb.shape[2]), rgb.dtype)
    out_e = np.zeros((h, w, enc.shape[2]), enc.dtype)
    out_l = np.full((h, w), VOID, labels.dtype)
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
    crop = cfg.crop_size()
    if cfg.scale_max != 1.0 or cfg.scale_min != 1.0:
        rgb, enc, labels = scale_crop(rgb, enc, labels, float(rng.uniform(cfg.scale_min, cfg.scale_max)), rng,
                                      None if crop is None else crop[::-1])
    elif crop is not None:
        rgb, enc, labels = scale_crop(rgb, enc, labels, 1.0, rng, crop[::-1])
    if cfg.jitter > 0:
        b, c, s = rng.uniform(1 - cfg.jitter, 1 + cfg.jitter, 3)
        rgb = color_jitter(rgb, b, c, s)
    return np.ascontiguousarray(rgb), np.ascontiguousarray(enc), np.ascontiguousarray(labels)
