"""Depth cleanup: pure functions on float metres (NaN = invalid). Each step can be switched off.

Order in :func:`clean_depth`: invalid -> NaN, flying pixels, median, small-hole fill.
Flying pixels go first: a time-of-flight mixed pixel lies between the foreground and
the background, and a median would spread it before it is recognised.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from ..frame import FrameError, Intrinsics
from .shared import check_depth_array

MEDIAN_SIZES = (0, 3, 5, 7)


@dataclass
class CleanupConfig:
    #: valid range in metres; values outside (and 0, NaN, inf) become NaN
    min_m: float = 0.2
    max_m: float = 20.0
    #: flying (mixed) pixel removal at depth discontinuities
    flying: bool = True
    #: a pixel is flying when some 3x3 neighbour is nearer AND some is farther by more than
    #: flying_abs_m + flying_rel * depth (it lies in between, as a mixed pixel does)
    flying_abs_m: float = 0.05
    flying_rel: float = 0.03
    #: median filter size (0 = off). 7 is the paper's 7x7 (exact, slower); 3 and 5 are fast.
    #: Invalid pixels count as 0, so holes smaller than half the window fill and specks vanish.
    median_size: int = 5
    #: fill holes (connected invalid regions) of at most this many pixels (0 = off) ...
    hole_max_px: int = 16
    #: ... with the mean of the valid depths within this radius, if they agree within hole_rel
    hole_radius: int = 3
    hole_rel: float = 0.05

    def validate(self) -> None:
        if not (0 <= self.min_m < self.max_m):
            raise ValueError(f"min_m: expected 0 <= min_m < max_m, got {self.min_m} and {self.max_m}")
        if self.median_size not in MEDIAN_SIZES:
            raise ValueError(f"median_size: expected one of {MEDIAN_SIZES}, got {self.median_size}")
        if self.hole_max_px < 0 or self.hole_radius < 1:
            raise ValueError(f"hole_max_px: must be >= 0 (and hole_radius >= 1), got {self.hole_max_px}, {self.hole_radius}")
        if self.flying_abs_m < 0 or self.flying_rel < 0 or self.hole_rel < 0:
            raise ValueError("flying_abs_m: thresholds must be >= 0")

    def to_dict(self) -> dict:
        return asdict(self)


def _check(depth_m, where: str = "depth") -> np.ndarray:
    return check_depth_array(depth_m, where).astype(np.float32, copy=False)


def invalidate(depth_m: np.ndarray, min_m: float, max_m: float) -> np.ndarray:
    """0, NaN, inf and values outside [min_m, max_m] -> NaN (a new float32 array)."""
    d = _check(depth_m)
    # inclusive [lo, max_m]; lo > 0 also rejects 0 when min_m is 0; NaN is never in range
    lo = max(float(min_m), float(np.nextafter(np.float32(0), np.float32(1))))
    bad = cv2.inRange(d, lo, float(max_m)) == 0
    out = d.copy()
    np.copyto(out, np.float32(np.nan), where=bad)
    return out


def remove_flying_pixels(depth_m: np.ndarray, abs_m: float = 0.05, rel: float = 0.03) -> np.ndarray:
    """NaN where a pixel lies between a nearer and a farther 3x3 neighbour (mixed ToF pixel).

    A thin twig against the sky or a far background keeps its pixels: their neighbours
    are the twig itself or farther, never both nearer and farther.
    """
    d = _check(depth_m)
    k = np.ones((3, 3), np.uint8)
    near_src = d.copy()
    cv2.patchNaNs(near_src, float("inf"))  # invalid neighbours are neither nearer ...
    far_src = d.copy()
    cv2.patchNaNs(far_src, 0.0)  # ... nor farther
    nearest = cv2.erode(near_src, k, borderType=cv2.BORDER_CONSTANT, borderValue=float("inf"))
    farthest = cv2.dilate(far_src, k, borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
    thr = np.float32(rel) * d
    thr += np.float32(abs_m)
    # comparisons with NaN are false, so invalid pixels are never flying
    with np.errstate(invalid="ignore"):
        flying = np.subtract(d, nearest, out=nearest) > thr
        flying &= np.subtract(farthest, d, out=farthest) > thr
    out = d.copy()
    np.copyto(out, np.float32(np.nan), where=flying)
    return out


def median_filter(depth_m: np.ndarray, size: int) -> np.ndarray:
    """size x size median; invalid pixels count as 0 and a 0 result is invalid again."""
    d = _check(depth_m)
    if size == 0:
        return d.copy()
    if size not in MEDIAN_SIZES:
        raise ValueError(f"median_size: expected one of {MEDIAN_SIZES}, got {size}")
    z = d.copy()
    cv2.patchNaNs(z, 0.0)
    if size <= 5:
        m = cv2.medianBlur(z, size)  # exact for float32 up to 5x5 (border: replicate)
    else:
        m = _median_exact(z, size)
    np.copyto(m, np.float32(np.nan), where=m <= 0)
    return m


def _median_exact(z: np.ndarray, size: int) -> np.ndarray:
    """Exact median for sizes cv2 does not do in float (7x7), with the same replicated border."""
    r = size // 2
    padded = np.pad(z, r, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(padded, (size, size))
    out = np.empty(z.shape, np.float32)
    k = size * size // 2
    step = max(1, 65536 // z.shape[1])  # row blocks keep the window copy small
    for r0 in range(0, z.shape[0], step):
        block = win[r0:r0 + step].reshape(-1, size * size)
        out[r0:r0 + step] = np.partition(block, k, axis=1)[:, k].reshape(-1, z.shape[1])
    return out


def _component_areas(lab: np.ndarray, n: int) -> np.ndarray:
    """Pixel count per label (labels 0..n-1); a histogram is cheaper than cv2's full stats."""
    if n <= 65536:
        return cv2.calcHist([lab.astype(np.uint16)], [0], None, [n], [0, n]).ravel()
    return np.bincount(lab.ravel(), minlength=n)


def fill_small_holes(depth_m: np.ndarray, max_px: int = 16, radius: int = 3, rel: float = 0.05) -> np.ndarray:
    """Fill invalid regions of at most ``max_px`` pixels with the mean of the valid depths within
    ``radius``, where those agree (max/min <= 1 + rel): a hole across an edge stays a hole,
    so filling never invents depth between a branch and the background."""
    d = _check(depth_m)
    invalid = ~np.isfinite(d)
    out = d.copy()
    if max_px <= 0 or not invalid.any() or invalid.all():
        return out
    n, lab = cv2.connectedComponents(invalid.view(np.uint8), connectivity=4)
    small_ids = np.nonzero(_component_areas(lab, n) <= max_px)[0]
    small_ids = small_ids[small_ids > 0]
    if small_ids.size == 0:
        return out
    lut = np.zeros(n, bool)
    lut[small_ids] = True
    holes = np.flatnonzero(invalid)
    small = holes[lut[lab.ravel()[holes]]]  # flat indices of the pixels of small holes
    # Only the windows around those pixels (a few percent of the frame) are summed, gathered from
    # a copy padded by ``radius`` with NaN (no depth), which the NaN-ignoring reductions skip.
    h, w = d.shape
    k = 2 * radius + 1
    padded = np.pad(d, radius, constant_values=np.nan)
    dy, dx = np.divmod(np.arange(k * k), k)
    offsets = dy * (w + k - 1) + dx  # window offsets in the padded grid, from its top-left corner
    rows, cols = np.divmod(small, w)
    vals = padded.ravel()[(rows * (w + k - 1) + cols)[:, None] + offsets[None, :]]
    present = ~np.isnan(vals)
    s = np.sum(vals, axis=1, dtype=np.float64, where=present).astype(np.float32)
    c = np.count_nonzero(present, axis=1).astype(np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        hi = np.fmax.reduce(vals, axis=1)
        lo = np.fmin.reduce(vals, axis=1)
        ok = (c > 0.5) & (hi <= lo * np.float32(1 + rel))
    out.ravel()[small[ok]] = s[ok] / c[ok]
    return out


def clean_depth(depth_m: np.ndarray, config: CleanupConfig | None = None) -> np.ndarray:
    """All enabled cleanup steps; float32 metres, NaN invalid."""
    cfg = config or CleanupConfig()
    d = invalidate(depth_m, cfg.min_m, cfg.max_m)
    if cfg.flying:
        d = remove_flying_pixels(d, cfg.flying_abs_m, cfg.flying_rel)
    if cfg.median_size:
        d = median_filter(d, cfg.median_size)
    if cfg.hole_max_px:
        d = fill_small_holes(d, cfg.hole_max_px, cfg.hole_radius, cfg.hole_rel)
    return d


def register_depth(depth_m: np.ndarray, depth_intr: Intrinsics, color_intr: Intrinsics,
                   color_from_depth: np.ndarray) -> np.ndarray:
    """Depth re-projected onto the colour camera's grid (float32 metres = colour-camera z, NaN empty).

    color_from_depth: 4x4 rigid transform taking depth-camera points into the colour camera.
    Where several depth pixels land on one colour pixel the nearest wins (occlusion).
    """
    d = _check(depth_m)
    if d.shape != depth_intr.shape:
        raise FrameError(f"depth: expected {depth_intr.height}x{depth_intr.width} to match the depth intrinsics, got {d.shape}")
    t = np.asarray(color_from_depth, np.float64)
    if t.shape != (4, 4) or not np.allclose(t[3], (0, 0, 0, 1)):
        raise FrameError(f"color_from_depth: expected a 4x4 rigid transform, got shape {t.shape}")
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    z = d[v, u].astype(np.float64)
    p = np.stack([(u - depth_intr.cx) / depth_intr.fx * z, (v - depth_intr.cy) / depth_intr.fy * z, z])
    q = t[:3, :3] @ p + t[:3, 3:4]
    out = np.full(color_intr.shape, np.nan, np.float32)
    front = q[2] > 1e-6
    q = q[:, front]
    uc = np.rint(q[0] / q[2] * color_intr.fx + color_intr.cx).astype(np.int64)
    vc = np.rint(q[1] / q[2] * color_intr.fy + color_intr.cy).astype(np.int64)
    inside = (uc >= 0) & (uc < color_intr.width) & (vc >= 0) & (vc < color_intr.height)
    idx = vc[inside] * color_intr.width + uc[inside]
    zc = q[2, inside]
    order = np.lexsort((zc, idx))  # by pixel, nearest first
    idx, zc = idx[order], zc[order]
    first = np.ones(idx.shape, bool)
    first[1:] = idx[1:] != idx[:-1]
    out.reshape(-1)[idx[first]] = zc[first]
    return out
