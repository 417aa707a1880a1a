"""The exact HHA path: float64 numpy/cv2, reproducing the reference (Gupta et al.).

Geometry (:func:`geometry`): normals of 7x7 plane fits, gravity (given or estimated from
21x21 normals), height above the floor and angle with gravity, in centimetres as the
reference computes them, so its constants and thresholds (the -90/-130 cm virtual floor)
apply unchanged. Encodings: :func:`encode_gupta` (the reference's constants, bit-compatible
with the MATLAB code) and :func:`encode_normalized` (the tree paper's ranges). This is the
``gupta`` path where numba is not installed, the ``normalized`` / ``ha`` path with
``exact=True``, and the oracle of the compiled kernels (edge.depth.hha_numba).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..frame import Intrinsics
from .gravity import estimate_from_normals, require_count, rotation_to_gravity
from .normals import FitInput, clamped_arccos, fit_input, pixel_rays, plane_normals_from, unit_normals
from .shared import (ANGLE_RADIUS, GRAVITY_RADIUS, MIN_GRAVITY_NORMALS, HhaRanges, check_depth, check_gravity,
                     check_missing, floor_or_fallback)


@dataclass
class HhaGeometry:
    """Float channels before encoding. Height and depth in cm (as the reference), angle in degrees."""

    z_cm: np.ndarray  # camera depth in cm, 0 where the depth is invalid
    valid: np.ndarray  # bool: depth valid and not in the missing mask
    height_cm: np.ndarray
    angle_deg: np.ndarray  # 180 where the 7x7 window has no valid sample
    gravity: np.ndarray
    gravity_estimated: bool
    floor_cm: float | None = None  # the lowest-point floor used (None when camera_height was given)


def _normals_input(depth_m: np.ndarray, missing: np.ndarray | None):
    z_cm = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m * 100.0, 0.0)
    valid = z_cm > 0
    if missing is not None:
        valid &= ~missing
    return z_cm, valid


def estimate_gravity(depth_m: np.ndarray, intrinsics: Intrinsics, missing: np.ndarray | None,
                     min_normals: int) -> np.ndarray:
    """Gravity by the reference's scheme on 21x21 normals (inputs already checked)."""
    z_cm, valid = _normals_input(depth_m, missing)
    return _estimate_from(z_cm, valid, intrinsics, min_normals)


def _estimate_from(z_cm, valid, intrinsics, min_normals, prepared: FitInput | None = None) -> np.ndarray:
    require_count(int(valid.sum()), min_normals, "valid depth pixels")
    normals = unit_normals(*plane_normals_from(prepared or fit_input(z_cm, valid, intrinsics), GRAVITY_RADIUS))
    return estimate_from_normals(normals, min_normals)


def geometry(depth_m: np.ndarray, intrinsics: Intrinsics, *, gravity=None, camera_height: float | None = None,
             missing: np.ndarray | None = None, need_height: bool = True,
             min_gravity_normals: int = MIN_GRAVITY_NORMALS) -> HhaGeometry:
    """Disparity, height and angle channels as floats (see the module doc)."""
    d = check_depth(depth_m, intrinsics).astype(np.float64, copy=False)
    g = check_gravity(gravity)
    return _geometry(d, intrinsics, g, camera_height, check_missing(missing, intrinsics.shape), need_height,
                     min_gravity_normals)


def _geometry(d: np.ndarray, intrinsics: Intrinsics, g: np.ndarray | None, camera_height: float | None,
              missing: np.ndarray | None, need_height: bool, min_gravity_normals: int) -> HhaGeometry:
    z_cm, valid = _normals_input(d, missing)
    estimated = g is None
    prepared = fit_input(z_cm, valid, intrinsics)  # shared by both window sizes
    if g is None:
        g = _estimate_from(z_cm, valid, intrinsics, min_gravity_normals, prepared)
    angle = angle_with_gravity(*plane_normals_from(prepared, ANGLE_RADIUS), g)
    height = None
    floor = None
    if need_height:
        # h = -(R_g^T P)_y = -Z * (R01*u + R11*v + R21), P the point of the (filled) depth
        r = rotation_to_gravity(g)
        u, v = pixel_rays(intrinsics)
        factor = (r[0, 1] * u)[None, :] + (r[1, 1] * v + r[2, 1])[:, None]
        height = np.multiply(z_cm, factor)
        np.negative(height, out=height)
        if camera_height is not None:
            height += 100.0 * float(camera_height)
        else:
            floor = floor_or_fallback(float(height.min()))
            height -= floor
    return HhaGeometry(z_cm=z_cm, valid=valid, height_cm=height, angle_deg=angle, gravity=g,
                       gravity_estimated=estimated, floor_cm=floor)


def angle_with_gravity(a: np.ndarray, b: np.ndarray, c: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Degrees between the normals (a, b, c) (not normalised) and g; 180 where there is no normal."""
    cos = a * g[0]
    cos += b * g[1]
    cos += c * g[2]
    norm2 = a * a
    norm2 += b * b
    norm2 += c * c
    np.sqrt(norm2, out=norm2)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos /= norm2
    return np.degrees(clamped_arccos(cos), out=cos)


def round_half_away_u8(x: np.ndarray) -> np.ndarray:
    """MATLAB uint8(): round half away from zero, saturate to [0, 255], NaN -> 0.

    For x >= 0 that is floor(x) + (frac >= 0.5), with frac = x - floor(x) exact in floating
    point (floor(x + 0.5) is not: 0.49999999999999994 + 0.5 rounds to 1.0). Every x < 0
    saturates to 0 either way, so no sign handling is needed. The integral result goes
    through one saturating cv2 pass (integers convert exactly; NaN -> 0).
    """
    y = np.floor(x)
    with np.errstate(invalid="ignore"):
        up = np.subtract(x, y) >= 0.5
    y += up
    np.minimum(y, 255.0, out=y)  # keeps +inf off cv2's saturate (which maps inf to 0); NaN stays NaN -> 0
    return cv2.addWeighted(y, 1.0, y, 0.0, 0.0, dtype=cv2.CV_8U)


def encode_gupta(geo: HhaGeometry) -> np.ndarray:
    """The reference's constants. Invalid depth has no code here: it reads as near (255)."""
    disparity = np.maximum(geo.z_cm, 100.0)
    np.divide(31000.0, disparity, out=disparity)
    angle = np.add(geo.angle_deg, 38.0)
    return cv2.merge([round_half_away_u8(disparity), round_half_away_u8(geo.height_cm), round_half_away_u8(angle)])


def _scale(x: np.ndarray, lo: float, hi: float, invert: bool = False) -> np.ndarray:
    """Linear map of [lo, hi] (clipped) onto [1, 255]; inverted maps lo to 255."""
    t = (np.clip(x, lo, hi) - lo) * (254.0 / (hi - lo))
    if invert:
        t = 254.0 - t
    return np.floor(t + 1.5).astype(np.uint8)  # 1 + round(t), t in [0, 254]


def encode_normalized(geo: HhaGeometry, ranges: HhaRanges, channels: str = "hha") -> np.ndarray:
    """The paper's encoding: [1, 255] per channel over the training range, 0 = invalid depth."""
    depth_m = geo.z_cm / 100.0
    planes = [_scale(depth_m, ranges.depth_min, ranges.depth_max, invert=True)]
    if channels == "hha":
        planes.append(_scale(geo.height_cm / 100.0, ranges.height_min, ranges.height_max))
    planes.append(_scale(geo.angle_deg, ranges.angle_min, ranges.angle_max))
    out = np.stack(planes, axis=-1)
    out[~geo.valid] = 0
    return out


def encode(depth_m: np.ndarray, intrinsics: Intrinsics, encoding: str, gravity: np.ndarray | None,
           camera_height: float | None, ranges: HhaRanges, missing: np.ndarray | None, min_gravity_normals: int,
           workspace=None):
    """One encoding of checked inputs -> (image, or None when no pixel has depth; gravity; estimated)."""
    d = depth_m.astype(np.float64, copy=False)
    if not np.any(np.isfinite(d) & (d > 0)):
        return None, gravity, False
    geo = _geometry(d, intrinsics, gravity, camera_height, missing, encoding != "ha", min_gravity_normals)
    if encoding == "gupta":
        img = encode_gupta(geo)
    else:
        img = encode_normalized(geo, ranges, "hha" if encoding == "normalized" else "ha")
    return img, geo.gravity, geo.gravity_estimated
