"""Pure pre- and post-processing between frame arrays and network tensors."""
from __future__ import annotations

import cv2
import numpy as np


def to_input(img: np.ndarray, width: int, height: int, mean, std, *, nearest: bool = False,
             scale: float = 1 / 255) -> np.ndarray:
    """uint8 HxWxC image -> float32 [1, C, height, width], (x * scale - mean) / std per channel.

    Colour is resized with area averaging; depth encodings with nearest neighbour, since
    averaging across a depth edge (or into the invalid code 0) invents surfaces.
    """
    if img.ndim == 2:
        img = img[..., None]
    if img.shape[1] != width or img.shape[0] != height:
        interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if img.shape[1] > width else cv2.INTER_LINEAR)
        img = cv2.resize(np.ascontiguousarray(img), (width, height), interpolation=interp)
        if img.ndim == 2:
            img = img[..., None]
    h, w, c = img.shape
    mul = np.float32(scale) / np.asarray(std, np.float32).reshape(c)
    shift = np.asarray(mean, np.float32).reshape(c) / np.asarray(std, np.float32).reshape(c)
    out = np.empty((1, c, h, w), np.float32)
    # plane by plane into the NCHW tensor: the same float32 arithmetic as (x * mul - shift) on the
    # whole HxWxC image, without its two temporaries and the transposing copy (a third of the time)
    for k, plane in enumerate(cv2.split(np.ascontiguousarray(img)) if c > 1 else (img[..., 0],)):
        np.multiply(plane, mul[k], out=out[0, k])
        out[0, k] -= shift[k]
    return out


def argmax_channels(z: np.ndarray) -> np.ndarray:
    """KxHxW scores -> uint8 HxW index of the largest (the first one on ties, as np.argmax).

    One pass per class over contiguous planes: np.argmax along the leading axis strides
    across planes and costs about twice as much for the handful of classes a model has.
    """
    best = z[0].copy()
    labels = np.zeros(z.shape[1:], np.uint8)
    higher = np.empty(z.shape[1:], bool)
    for k in range(1, z.shape[0]):
        np.greater(z[k], best, out=higher)  # strict: an equal score keeps the earlier class
        np.putmask(labels, higher, k)
        np.maximum(best, z[k], out=best)
    return labels


def labels_from_logits(logits: np.ndarray, want_confidence: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """[1, K, H, W] logits -> uint8 labels HxW and (optionally) float32 softmax max-probability."""
    z = logits[0]
    labels = argmax_channels(z)
    if not want_confidence:
        return labels, None
    m = z.max(axis=0)
    s = np.exp(z - m).sum(axis=0)
    return labels, (1.0 / s).astype(np.float32)  # max softmax = exp(0) / sum


def to_frame_size(arr: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bring labels (nearest) or confidence back to the frame's size."""
    if arr.shape[1] == width and arr.shape[0] == height:
        return arr
    return cv2.resize(arr, (width, height), interpolation=cv2.INTER_NEAREST)
