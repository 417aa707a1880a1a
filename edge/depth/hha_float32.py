"""Float32 HHA geometry for the network encodings (``normalized``, ``ha``).

The network encodings need not be bit-compatible with the MATLAB reference (only
``gupta`` must be), so they take this path: float32 data throughout, cv2 separable sums with
zero padding (BORDER_CONSTANT), and no work the given inputs make unnecessary (no 21x21
normals when gravity is given, no lowest-point search when the camera height is given, no
height at all for ``ha``; the uint8 scaling is one saturating cv2 pass per channel).

The plane fit is :func:`edge.depth.normals.local_plane_fit`, the same one the exact path
uses, fed float32: 1/Z = alpha*dx + beta*dy + gamma in window-local pixel offsets. Where the
window is full its normal matrix is constant and diagonal (three data sums give the normal);
windows cut by holes or the border (~6 % of pixels at 7x7 on the bench scene) are gathered
and solved with the closed-form adjugate of the 3x3 normal matrix, whose entries are sums of
small integers (exact in float32). Sums over an empty window are direct sums of zeros, so
exactly 0: the normal is (0, 0, 0) -> angle 180, as the reference's "empty window is NaN"
rule (no float residue of an emptied running sum can fake a normal).

Where it differs from the exact (float64) path: the data sums (1/Z weighted by 1, dx, dy)
are float32, about 1e-7 relative. The angle differs by well under 0.1 degree on
well-supported pixels (7x7 window with 0 or >= 11 valid samples); on windows with 1-10
samples the fit is ill-conditioned and any two implementations disagree.
tests/test_hha_fast.py states and checks the tolerances.

Gravity, when it has to be estimated here, comes from 21x21-footprint plane fits on a
grid subsampled by :func:`gravity_stride` (s = 1 at 160 px width, 2 at 320, 3 at 480, 4 from
640; the depth sampled every s-th pixel and fitted in (2*round(10/s)+1)^2 windows of that
grid, i.e. about the same footprint with 1/s^2 of the samples), followed by the reference's
45/15 degree iterations. It agrees with the exact estimate within 0.3 degrees on the test
scenes (measured: <= 0.1 at 512x424 with s = 3); ``gupta`` always uses the exact one.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from ..frame import Intrinsics
from .gravity import estimate_from_normals, require_count, rotation_to_gravity
from .normals import camera_normals, clamped_arccos, local_plane_fit, pixel_rays, unit_normals
from .shared import ANGLE_RADIUS, GRAVITY_RADIUS, HhaRanges, floor_or_fallback

#: pixels of the full grid per gravity-grid step: about one per 160 pixels of width, at most 4
#: (so the subsampled grid keeps >= ~160 columns and the 21x21 footprint >= 5 samples across)
GRAVITY_MAX_STRIDE = 4


def gravity_stride(width: int) -> int:
    return int(min(GRAVITY_MAX_STRIDE, max(1, round(width / 160))))


def _inverse_depth(depth_m: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """1/Z where valid, else 0 (float32)."""
    inv = cv2.divide(1.0, np.ascontiguousarray(depth_m))
    return cv2.bitwise_and(inv, inv, mask=np.ascontiguousarray(valid, bool).view(np.uint8))


def angle_deg_f32(depth_m: np.ndarray, valid: np.ndarray, filled: np.ndarray, intr: Intrinsics,
                  g: np.ndarray, radius: int = ANGLE_RADIUS, degrees: bool = True) -> np.ndarray:
    """Degrees between the 7x7 plane-fit normal and gravity g; 180 where the window is empty.
    (Radians with degrees=False: the encoder folds the conversion into its scale.)

    depth_m: float32 metres (used where ``valid``); filled: bool, where the (filled) depth is
    positive; the normal is oriented away from the camera as the reference does.
    """
    u, v = pixel_rays(intr, np.float32)
    alpha, beta, gamma = local_plane_fit(_inverse_depth(depth_m, valid), valid, radius, filled,
                                         u, v, intr.fx, intr.fy)
    gx, gy, gz = (float(x) for x in g)
    fx, fy = np.float32(intr.fx), np.float32(intr.fy)
    # n = (a, b, c) = (fx*alpha, fy*beta, gamma - a*u - b*v); n . g folds into per-column and
    # per-row coefficients of alpha and beta.
    dot = alpha * (fx * (np.float32(gx) - u * np.float32(gz)))[None, :]
    dot += beta * (fy * (np.float32(gy) - v * np.float32(gz)))[:, None]
    dot += gamma * np.float32(gz)
    a, b, c = camera_normals(alpha, beta, gamma, intr.fx, intr.fy, u, v)
    norm = cv2.magnitude(cv2.magnitude(a, b), c)  # |n| in two passes
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.divide(dot, norm, out=dot)
    clamped_arccos(cos)  # an empty window has n = 0 -> NaN -> 180 degrees
    if degrees:
        cos *= np.float32(180.0 / math.pi)
    return cos


def height_cm_f32(depth_m: np.ndarray, intr: Intrinsics, g: np.ndarray, camera_height: float | None,
                  filled: np.ndarray):
    """Height in cm: above the ground when camera_height (m) is given, else above the lowest point
    (with the reference's -90/-130 cm virtual floor). NaN where the depth is NaN (the caller
    zeroes invalid pixels). Returns (height, floor_cm or None)."""
    r = rotation_to_gravity(g)
    u, v = pixel_rays(intr, np.float32)
    # h = -(R^T P)_y = -Z * (R01*u + R11*v + R21), in cm
    factor = (np.float32(-100.0 * r[0, 1]) * u)[None, :] + \
        (np.float32(-100.0 * r[1, 1]) * v + np.float32(-100.0 * r[2, 1]))[:, None]
    height = np.multiply(depth_m, factor, out=factor)
    if camera_height is not None:
        height += np.float32(100.0 * camera_height)
        return height, None
    # the reference's lowest point counts pixels without depth as the camera centre (h = 0)
    low = float(np.fmin.reduce(height, axis=None, initial=np.inf, where=filled))
    floor = floor_or_fallback(min(low, 0.0) if not filled.all() else low)
    height -= np.float32(floor)
    return height, floor


def gravity_normals_f32(depth_m: np.ndarray, valid: np.ndarray, intr: Intrinsics,
                        stride: int, radius: int = GRAVITY_RADIUS) -> np.ndarray:
    """Unit normals (3 x K, float64) of plane fits with a (2*radius+1)-pixel footprint on a
    grid subsampled by ``stride``: the fit uses every ``stride``-th sample of the footprint."""
    sub_r = max(1, round(radius / stride))
    d = depth_m[::stride, ::stride]
    ok = valid[::stride, ::stride]
    h, w = d.shape
    # the subsampled grid's pixel (i, j) is the full grid's (stride*i, stride*j)
    sub = Intrinsics(intr.fx / stride, intr.fy / stride, intr.cx / stride, intr.cy / stride, w, h)
    u, v = pixel_rays(sub, np.float32)
    alpha, beta, gamma = local_plane_fit(_inverse_depth(d, ok), ok, sub_r, np.ascontiguousarray(d > 0),
                                         u, v, sub.fx, sub.fy)
    return unit_normals(*camera_normals(alpha, beta, gamma, sub.fx, sub.fy, u, v))


def estimate_gravity_f32(depth_m: np.ndarray, valid: np.ndarray, intr: Intrinsics, min_normals: int,
                         stride: int | None = None) -> np.ndarray:
    stride = gravity_stride(intr.width) if stride is None else int(stride)
    # as the exact path: too sparse to trust any plane fit
    require_count(int(np.count_nonzero(valid)), min_normals, "valid depth pixels")
    # each subsampled normal stands for stride^2 pixels of the full grid
    return estimate_from_normals(gravity_normals_f32(depth_m, valid, intr, stride), min_normals,
                                 represented=stride * stride)


def scale_u8(x: np.ndarray, lo: float, hi: float, invert: bool = False, unit: float = 1.0) -> np.ndarray:
    """Linear map of unit*x over [lo, hi] (clipped) onto [1, 255] as uint8; inverted maps lo to 255.

    One saturating cv2 pass (rounding half to even, NaN -> 0) and a clip at 1; the caller
    zeroes invalid pixels afterwards.
    """
    k = 254.0 / (hi - lo)
    if invert:  # 255 - k (x - lo)
        scale, offset = -k * unit, 255.0 + k * lo
    else:  # 1 + k (x - lo)
        scale, offset = k * unit, 1.0 - k * lo
    out = cv2.addWeighted(x, scale, x, 0.0, offset, dtype=cv2.CV_8U)
    return cv2.max(out, 1)


def encode(depth_m: np.ndarray, intrinsics: Intrinsics, encoding: str, gravity: np.ndarray | None,
           camera_height: float | None, ranges: HhaRanges, missing: np.ndarray | None, min_gravity_normals: int,
           workspace=None):
    """``normalized`` or ``ha`` of checked inputs -> (image, or None when no pixel has depth;
    gravity; estimated). No work that the given inputs make unnecessary (no 21x21 normals when
    gravity is given, no height at all for ``ha``)."""
    d = depth_m.astype(np.float32, copy=False)
    filled = (d > 0) & (d < np.inf)  # NaN compares false
    if not filled.any():
        return None, gravity, False
    valid = filled if missing is None else filled & ~missing
    g = gravity
    if g is None:
        g = estimate_gravity_f32(d, valid, intrinsics, min_gravity_normals)
    planes = [scale_u8(d, ranges.depth_min, ranges.depth_max, invert=True)]
    if encoding == "normalized":
        height, _ = height_cm_f32(d, intrinsics, g, camera_height, filled)
        planes.append(scale_u8(height, ranges.height_min, ranges.height_max, unit=0.01))
    angle_rad = angle_deg_f32(d, valid, filled, intrinsics, g, degrees=False)
    planes.append(scale_u8(angle_rad, ranges.angle_min, ranges.angle_max, unit=180.0 / math.pi))
    img = cv2.merge(planes)
    img = cv2.bitwise_and(img, img, mask=valid.view(np.uint8))  # 0 = invalid depth
    return img, g, gravity is None
