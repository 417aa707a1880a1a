"""Depth encoders and depth-noise models, by name, behind one calling convention.

encoder(depth_m, intrinsics, gravity, camera_height) -> uint8 HxWxC (0 = invalid depth)
noise(depth_m, intrinsics, rng) -> float32 HxW depth in metres (NaN = invalid)

"hha", "ha" and "gupta" are the HHA developer's edge.depth.hha (imported when first used;
that module lands on main separately). "kinect" is edge.depth.kinect_noise. The
"standin_*" entries are small, deliberately simple stand-ins so training, tests and smoke
experiments run before those modules land; model.json records which one a model used.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

ENCODERS = ("hha", "ha", "gupta", "inverse_depth", "standin_hha", "standin_ha")
NOISES = ("none", "kinect", "standin_gaussian")
CHANNELS = {"hha": 3, "ha": 2, "gupta": 3, "inverse_depth": 1, "standin_hha": 3, "standin_ha": 2}
# ranges of the stand-ins (metres, degrees); mapped linearly onto 1..255
STANDIN_RANGES = {"depth_m": [0.3, 12.0], "height_m": [-1.0, 8.0], "angle_deg": [0.0, 180.0]}


def _to_u8(x: np.ndarray, lo: float, hi: float, valid: np.ndarray, inverse: bool = False) -> np.ndarray:
    t = np.clip((np.nan_to_num(x, nan=lo) - lo) / (hi - lo), 0, 1)
    if inverse:
        t = 1 - t
    return np.where(valid, 1 + np.round(t * 254), 0).astype(np.uint8)


def inverse_depth(depth_m, intrinsics, gravity=None, camera_height=None) -> np.ndarray:
    """1 channel: nearest depth -> 255, farthest -> 1, invalid -> 0 (the paper's depth channel)."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    lo, hi = STANDIN_RANGES["depth_m"]
    return _to_u8(depth_m, lo, hi, valid, inverse=True)[..., None]


def standin_hha(depth_m, intrinsics, gravity=None, camera_height=None, channels=(0, 1, 2)) -> np.ndarray:
    """Inverse depth, height above ground, angle of the normal to 'up'. Normals from the
    cross product of the point cloud's image-space differences; no hole filling."""
    z = np.asarray(depth_m, np.float32)
    valid = np.isfinite(z) & (z > 0)
    h, w = z.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    zz = np.where(valid, z, 0)
    pts = np.stack([(u - intrinsics.cx) / intrinsics.fx * zz, (v - intrinsics.cy) / intrinsics.fy * zz, zz], -1)
    g = np.asarray(gravity if gravity is not None else (0.0, 1.0, 0.0), np.float32)
    g = g / max(float(np.linalg.norm(g)), 1e-9)
    cam_h = float(camera_height) if camera_height is not None else 0.0
    height = cam_h - pts @ g  # gravity points down, so height grows against it
    du = np.gradient(pts, axis=1)
    dv = np.gradient(pts, axis=0)
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    angle = np.degrees(np.arccos(np.clip(np.abs(n @ -g), 0, 1)))
    r = STANDIN_RANGES
    chans = [_to_u8(z, *r["depth_m"], valid, inverse=True), _to_u8(height, *r["height_m"], valid),
             _to_u8(angle, *r["angle_deg"], valid)]
    return np.stack([chans[c] for c in channels], -1)


def standin_ha(depth_m, intrinsics, gravity=None, camera_height=None) -> np.ndarray:
    return standin_hha(depth_m, intrinsics, gravity, camera_height, channels=(0, 2))


def depth_encoder(name: str, ranges=None) -> Callable:
    if name not in ENCODERS:
        raise ValueError(f"data.depth_encoding: unknown encoding {name!r}; choose one of {', '.join(ENCODERS)}")
    if name == "inverse_depth":
        return inverse_depth
    if name == "standin_hha":
        return standin_hha
    if name == "standin_ha":
        return standin_ha
    try:
        from edge.depth.hha import hha
    except ImportError as exc:
        raise ValueError(f"data.depth_encoding: {name!r} needs edge.depth.hha, which is not installed here "
                         f"({exc}); use 'standin_hha' / 'standin_ha' until it lands") from None
    encoding = "normalized" if name == "hha" else name

    def encode(depth_m, intrinsics, gravity=None, camera_height=None):
        kw = {"ranges": ranges} if ranges is not None else {}
        return hha(depth_m, intrinsics, encoding=encoding, gravity=gravity, camera_height=camera_height, **kw)

    return encode


def encoder_ranges(name: str, ranges=None) -> dict | None:
    """The ranges an encoder maps onto 1..255, for model.json."""
    if name.startswith("standin") or name == "inverse_depth":
        return dict(STANDIN_RANGES)
    if ranges is None:
        try:
            from edge.depth.hha import HhaRanges
        except ImportError:
            return None
        ranges = HhaRanges()  # what hha() uses when given no ranges
    return dataclasses.asdict(ranges) if dataclasses.is_dataclass(ranges) else dict(ranges)


def standin_gaussian(depth_m, intrinsics, rng: np.random.Generator) -> np.ndarray:
    """Axial Gaussian noise growing with the square of depth (sigma 1.2 mm + 1.9 mm/m^2 (z-0.4)^2)."""
    z = np.asarray(depth_m, np.float32)
    sigma = 0.0012 + 0.0019 * (np.nan_to_num(z) - 0.4) ** 2
    return (z + rng.standard_normal(z.shape).astype(np.float32) * sigma).astype(np.float32)


def depth_noise(name: str) -> Callable | None:
    if name not in NOISES:
        raise ValueError(f"data.noise: unknown noise model {name!r}; choose one of {', '.join(NOISES)}")
    if name == "none":
        return None
    if name == "standin_gaussian":
        return standin_gaussian
    try:
        from edge.depth.kinect_noise import kinect_noise
    except ImportError as exc:
        raise ValueError(f"data.noise: 'kinect' needs edge.depth.kinect_noise, which is not installed here "
                         f"({exc}); use 'standin_gaussian' until it lands") from None
    return lambda depth_m, intrinsics, rng: kinect_noise(depth_m, intrinsics, rng)
