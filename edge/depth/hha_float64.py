"""HHA and HA encodings of metric depth (Gupta et al., ECCV 2014; Digumarti et al., ICRA 2019).

Three steps, each a pure function:
1. geometry: normals (7x7 plane fit), gravity (given or estimated from 21x21 normals),
   height above the floor and angle with gravity -> :class:`HhaGeometry` (float channels);
2. encoding to uint8:
   - ``gupta``: the reference's fixed constants (disparity 31000 / max(Z_cm, 100), height
     in cm above the lowest point, angle + 38), bit-compatible with the MATLAB code;
   - ``normalized``: the tree paper's; each channel's training range (:class:`HhaRanges`)
     maps linearly to [1, 255], 0 marks invalid depth, depth inverted (nearest = 255);
   - ``ha``: the normalized depth and angle channels only, for when height is unknown.
Channel order is R = disparity/depth, G = height, B = angle, as in the reference PNGs.

Two numeric paths: ``gupta`` (and ``exact=True``) is float64 and reproduces the reference
(``gupta`` runs on compiled numba kernels, :mod:`edge.depth.hha_numba`, when numba is
installed, and on the numpy/cv2 code below otherwise; both give the same uint8);
``normalized`` and ``ha`` default to the float32 path of :mod:`edge.depth.hha_float32`,
several times faster and within one uint8 level of the exact path.

Geometry is computed in centimetres, as the reference does, so its constants and
thresholds (the -90/-130 cm virtual floor) apply unchanged.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Mapping

import cv2
import numpy as np

from ..frame import FrameError, Intrinsics
from .gravity import GravityEstimateError, check_support, gravity_from_normals, rotation_to_gravity
from .hha_float32 import angle_deg_f32, estimate_gravity_f32, height_cm_f32, scale_u8
from .normals import FitInput, fit_input, plane_normals_from

ENCODINGS = ("gupta", "normalized", "ha")
ANGLE_RADIUS = 3  # 7x7 window for the angle channel
GRAVITY_RADIUS = 10  # 21x21 window for the gravity estimate
FLOOR_FALLBACK_CM = (-90.0, -130.0)  # lowest point above -90 cm -> assume a floor at -130 cm
MIN_GRAVITY_NORMALS = 500
#: median valid depth beyond this is not metres (a depth camera does not see 150 m)
PLAUSIBLE_MEDIAN_M = 150.0


@dataclass
class HhaRanges:
    """Training ranges of the ``normalized`` / ``ha`` channels; they travel with a trained model.

    Defaults suit trees: the camera 1-8 m from trees up to about 25 m tall, looking
    up into the crown (depth up to 20 m), heights from slightly below the ground
    (noise, slopes) to the top of a tall tree, and the full angle range.
    """

    depth_min: float = 0.5
    depth_max: float = 20.0
    height_min: float = -1.0
    height_max: float = 25.0
    angle_min: float = 0.0
    angle_max: float = 180.0

    def __post_init__(self) -> None:
        for lo, hi in (("depth_min", "depth_max"), ("height_min", "height_max"), ("angle_min", "angle_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            if not (math.isfinite(a) and math.isfinite(b) and a < b):
                raise ValueError(f"{lo}: expected {lo} < {hi}, got {a} and {b}")
        if self.depth_min <= 0:
            raise ValueError(f"depth_min: must be > 0 metres, got {self.depth_min}")

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "HhaRanges":
        known = {f for f in cls.__dataclass_fields__}
        bad = set(d) - known
        if bad:
            raise ValueError(f"{sorted(bad)[0]}: unknown HHA range key (known: {', '.join(sorted(known))})")
        return cls(**{k: float(v) for k, v in d.items()})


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


@dataclass
class HhaResult:
    image: np.ndarray
    gravity: np.ndarray | None
    gravity_estimated: bool = False
    all_invalid: bool = False
    notes: list[str] = field(default_factory=list)


#: the smallest image side HHA is computed for (a 1-pixel side has no neighbourhood to fit)
MIN_SIDE = 2


def check_depth_input(depth_m: Any, intrinsics: Intrinsics, where: str = "depth") -> np.ndarray:
    """Type, shape and unit checks; returns float64 metres with invalid as NaN."""
    return _checked_depth(depth_m, intrinsics, where).astype(np.float64, copy=False)


def _checked_depth(depth_m: Any, intrinsics: Intrinsics, where: str = "depth") -> np.ndarray:
    """Type, shape and unit checks; returns the array itself (float32 or float64)."""
    if not isinstance(depth_m, np.ndarray) or depth_m.dtype not in (np.float32, np.float64) or depth_m.ndim != 2:
        desc = f"{depth_m.dtype} array of shape {depth_m.shape}" if isinstance(depth_m, np.ndarray) else type(depth_m).__name__
        hint = " (integer sensor units? divide by the depth scale first)" if isinstance(depth_m, np.ndarray) and depth_m.dtype.kind in "ui" else ""
        raise FrameError(f"{where}: expected float32 HxW metres, got {desc}{hint}")
    if depth_m.shape != intrinsics.shape:
        raise FrameError(f"{where}: expected {intrinsics.height}x{intrinsics.width} (HxW) to match the intrinsics, "
                         f"got {depth_m.shape[0]}x{depth_m.shape[1]}")
    if min(depth_m.shape) < MIN_SIDE:
        raise FrameError(f"{where}: {depth_m.shape[1]}x{depth_m.shape[0]} is too small for HHA "
                         f"(at least {MIN_SIDE}x{MIN_SIDE} pixels)")
    sample = depth_m[::7, ::7]
    sample = sample[np.isfinite(sample) & (sample > 0)]
    if sample.size:
        med = float(np.median(sample))
        if med > PLAUSIBLE_MEDIAN_M:
            raise FrameError(f"{where}: implausible units: median valid depth is {med:.0f} 'metres'; "
                             f"this looks like millimetres (divide by 1000) or another unit")
    return depth_m


def _normals_input(depth_m: np.ndarray, missing: np.ndarray | None):
    z_cm = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m * 100.0, 0.0)
    valid = z_cm > 0
    if missing is not None:
        valid &= ~missing
    return z_cm, valid


def _check_missing(missing, shape) -> np.ndarray | None:
    if missing is None:
        return None
    if not isinstance(missing, np.ndarray) or missing.shape != shape:
        got = missing.shape if isinstance(missing, np.ndarray) else type(missing).__name__
        raise FrameError(f"missing: expected a bool mask of {shape[0]}x{shape[1]} (HxW), got {got}")
    return missing.astype(bool, copy=False)


def _check_gravity(gravity) -> np.ndarray | None:
    if gravity is None:
        return None
    g = np.asarray(gravity, np.float64).reshape(-1)
    n = float(np.linalg.norm(g)) if g.shape == (3,) else 0.0
    if g.shape != (3,) or not math.isfinite(n) or n < 1e-9:
        raise FrameError(f"gravity: expected a non-zero 3-vector in the camera frame, got {gravity!r}")
    return g / n


def estimate_gravity(depth_m: np.ndarray, intrinsics: Intrinsics, *, missing: np.ndarray | None = None,
                     min_normals: int = MIN_GRAVITY_NORMALS, backend: str = "auto") -> np.ndarray:
    """Gravity (unit vector, camera frame, pointing down) by the reference's 45-then-15 degree scheme.

    Uses the normals of 21x21 plane fits. Raises GravityEstimateError when fewer than
    ``min_normals`` pixels have a normal (sparse or empty depth). backend: see :func:`hha`.
    """
    from .hha_numba import use_numba

    d = check_depth_input(depth_m, intrinsics)
    missing = _check_missing(missing, intrinsics.shape)
    if use_numba(backend):
        from . import hha_numba

        return hha_numba.estimate_gravity(d, intrinsics, missing, min_normals)
    z_cm, valid = _normals_input(d, missing)
    return _estimate_from(z_cm, valid, intrinsics, min_normals)


def _estimate_from(z_cm, valid, intrinsics, min_normals, prepared: FitInput | None = None) -> np.ndarray:
    if int(valid.sum()) < min_normals:
        raise GravityEstimateError(f"gravity: only {int(valid.sum())} valid depth pixels (need {min_normals})")
    a, b, c = plane_normals_from(prepared or fit_input(z_cm, valid, intrinsics), GRAVITY_RADIUS)
    norm2 = a * a
    norm2 += b * b
    norm2 += c * c
    keep = norm2 > 0  # windows without samples have no normal
    inv_norm = 1.0 / np.sqrt(norm2[keep])
    n2 = np.stack([a[keep] * inv_norm, b[keep] * inv_norm, c[keep] * inv_norm])
    if n2.shape[1] < min_normals:
        raise GravityEstimateError(f"gravity: only {n2.shape[1]} normals (need {min_normals})")
    g = gravity_from_normals(n2)
    check_support(n2, g)
    return g


def geometry(depth_m: np.ndarray, intrinsics: Intrinsics, *, gravity=None, camera_height: float | None = None,
             missing: np.ndarray | None = None, need_height: bool = True,
             min_gravity_normals: int = MIN_GRAVITY_NORMALS) -> HhaGeometry:
    """Disparity, height and angle channels as floats (see the module doc)."""
    d = check_depth_input(depth_m, intrinsics)
    g = _check_gravity(gravity)
    z_cm, valid = _normals_input(d, _check_missing(missing, intrinsics.shape))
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
        h, w = z_cm.shape
        u = (np.arange(w, dtype=np.float64) - intrinsics.cx) / intrinsics.fx
        v = (np.arange(h, dtype=np.float64) - intrinsics.cy) / intrinsics.fy
        factor = (r[0, 1] * u)[None, :] + (r[1, 1] * v + r[2, 1])[:, None]
        height = np.multiply(z_cm, factor)
        np.negative(height, out=height)
        if camera_height is not None:
            height += 100.0 * float(camera_height)
        else:
            floor = float(height.min())
            if floor > FLOOR_FALLBACK_CM[0]:
                floor = FLOOR_FALLBACK_CM[1]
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
    # MATLAB's max(-1, NaN) is -1: a pixel without a normal gets 180 degrees (fmax does the same)
    np.fmax(cos, -1.0, out=cos)
    np.fmin(cos, 1.0, out=cos)
    return np.degrees(np.arccos(cos, out=cos), out=cos)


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


def compute_hha(depth_m: np.ndarray, intrinsics: Intrinsics, *, encoding: str = "gupta", gravity=None,
                camera_height: float | None = None, ranges: HhaRanges | None = None,
                missing: np.ndarray | None = None,
                min_gravity_normals: int = MIN_GRAVITY_NORMALS, exact: bool = False,
                backend: str = "auto", workspace=None) -> HhaResult:
    """:func:`hha` with what a stage needs to know: the gravity used, whether it was estimated,
    whether the frame had no valid depth at all. Raises GravityEstimateError when gravity
    is not given and cannot be estimated.

    ``normalized`` and ``ha`` take the float32 path (:mod:`edge.depth.hha_float32`) unless
    ``exact``; ``gupta`` is always the exact, reference-compatible float64 path, on the
    compiled kernels of :mod:`edge.depth.hha_numba` when numba is there (``backend``).
    workspace: an :class:`edge.depth.hha_numba.Workspace` to reuse scratch buffers across
    calls (what a stage does); without one each call allocates its own."""
    from .hha_numba import use_numba

    if encoding not in ENCODINGS:
        raise ValueError(f"encoding: expected one of {', '.join(ENCODINGS)}, got {encoding!r}")
    compiled = use_numba(backend)
    if ranges is not None and not isinstance(ranges, HhaRanges):
        ranges = HhaRanges.from_dict(ranges)
    d = _checked_depth(depth_m, intrinsics)
    channels = 2 if encoding == "ha" else 3
    if encoding != "gupta" and not exact:
        return _compute_float32(d, intrinsics, encoding, _check_gravity(gravity), camera_height,
                                ranges or HhaRanges(), _check_missing(missing, intrinsics.shape),
                                min_gravity_normals)
    d = d.astype(np.float64, copy=False)
    if encoding == "gupta" and compiled:
        from .hha_numba import gupta_image

        g = _check_gravity(gravity)
        img, g, estimated, empty = gupta_image(d, intrinsics, g, camera_height,
                                               _check_missing(missing, intrinsics.shape),
                                               min_gravity_normals, workspace)
        if empty:
            return HhaResult(img, g, all_invalid=True, notes=["no valid depth"])
        return HhaResult(img, g, gravity_estimated=estimated)
    if not np.any(np.isfinite(d) & (d > 0)):
        return HhaResult(np.zeros(intrinsics.shape + (channels,), np.uint8), _check_gravity(gravity),
                         all_invalid=True, notes=["no valid depth"])
    geo = geometry(d, intrinsics, gravity=gravity, camera_height=camera_height, missing=missing,
                   need_height=encoding != "ha", min_gravity_normals=min_gravity_normals)
    if encoding == "gupta":
        img = encode_gupta(geo)
    else:
        img = encode_normalized(geo, ranges or HhaRanges(), "hha" if encoding == "normalized" else "ha")
    return HhaResult(img, geo.gravity, gravity_estimated=geo.gravity_estimated)


def hha(depth_m: np.ndarray, intrinsics: Intrinsics, *, encoding: str = "gupta", gravity=None,
        camera_height: float | None = None, ranges: HhaRanges | None = None,
        missing: np.ndarray | None = None, exact: bool = False, backend: str = "auto",
        workspace=None) -> np.ndarray:
    """HHA (HxWx3 uint8; HxWx2 for ``ha``) of depth in metres (float32/float64, NaN invalid).

    gravity: unit vector in the camera frame pointing down (estimated when None);
    camera_height: metres above the ground (height = camera_height + height relative to
    the camera, instead of the reference's lowest-point rule); missing: bool mask of
    pixels whose depth was filled in (the reference's raw == 0), excluded from normals;
    exact: compute ``normalized`` / ``ha`` in float64 like ``gupta`` (slower; the default
    float32 path agrees to within the tolerances of tests/test_hha_fast.py);
    backend: for ``gupta``, "auto" (compiled numba kernels when numba is importable and the
    environment variable ARBORSEG_NO_NUMBA is unset), "numba" or "numpy" (the numpy/cv2
    code; same uint8 output); workspace: see :func:`compute_hha`.
    """
    return compute_hha(depth_m, intrinsics, encoding=encoding, gravity=gravity, camera_height=camera_height,
                       ranges=ranges, missing=missing, exact=exact, backend=backend,
                       workspace=workspace).image


def _compute_float32(d: np.ndarray, intrinsics: Intrinsics, encoding: str, g: np.ndarray | None,
                     camera_height: float | None, ranges: HhaRanges, missing: np.ndarray | None,
                     min_gravity_normals: int) -> HhaResult:
    """The network encodings in float32; no work that the given inputs make unnecessary
    (no 21x21 normals when gravity is given, no height at all for ``ha``)."""
    d = d.astype(np.float32, copy=False)
    filled = (d > 0) & (d < np.inf)  # NaN compares false
    if not filled.any():
        channels = 2 if encoding == "ha" else 3
        return HhaResult(np.zeros(intrinsics.shape + (channels,), np.uint8), g, all_invalid=True,
                         notes=["no valid depth"])
    valid = filled if missing is None else filled & ~missing
    estimated = g is None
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
    return HhaResult(img, g, gravity_estimated=estimated)
