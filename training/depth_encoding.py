"""Depth encoders and depth-noise models, by name, behind one calling convention.

encoder(depth_m, intrinsics, gravity, camera_height) -> uint8 HxWxC (0 = invalid depth)
noise(depth_m, intrinsics, rng) -> float32 HxW depth in metres (NaN = invalid)

"hha", "ha" and "gupta" are edge.depth.hha, the encoder the edge runtime computes, so a
model trains on exactly what it will see; "inverse_depth" is the paper's 1-channel depth
image. "kinect" is edge.depth.kinect_noise. model.json records which one a model used.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

ENCODERS = ("hha", "ha", "gupta", "inverse_depth")
NOISES = ("none", "kinect")
CHANNELS = {"hha": 3, "ha": 2, "gupta": 3, "inverse_depth": 1}
# the inverse-depth image's range in metres, mapped linearly onto 255..1
INVERSE_DEPTH_RANGE = {"depth_m": [0.3, 12.0]}


def _to_u8(x: np.ndarray, lo: float, hi: float, valid: np.ndarray, inverse: bool = False) -> np.ndarray:
    t = np.clip((np.nan_to_num(x, nan=lo) - lo) / (hi - lo), 0, 1)
    if inverse:
        t = 1 - t
    return np.where(valid, 1 + np.round(t * 254), 0).astype(np.uint8)


def inverse_depth(depth_m, intrinsics, gravity=None, camera_height=None) -> np.ndarray:
    """1 channel: nearest depth -> 255, farthest -> 1, invalid -> 0 (the paper's depth channel)."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    lo, hi = INVERSE_DEPTH_RANGE["depth_m"]
    return _to_u8(depth_m, lo, hi, valid, inverse=True)[..., None]


def depth_encoder(name: str, ranges=None) -> Callable:
    if name not in ENCODERS:
        raise ValueError(f"data.depth_encoding: unknown encoding {name!r}; choose one of {', '.join(ENCODERS)}")
    if name == "inverse_depth":
        return inverse_depth
    from edge.depth.hha import hha

    encoding = "normalized" if name == "hha" else name

    def encode(depth_m, intrinsics, gravity=None, camera_height=None):
        kw = {"ranges": ranges} if ranges is not None else {}
        return hha(depth_m, intrinsics, encoding=encoding, gravity=gravity, camera_height=camera_height, **kw)

    return encode


def encoder_ranges(name: str, ranges=None) -> dict | None:
    """The ranges an encoder maps onto 1..255, for model.json."""
    if name == "inverse_depth":
        return dict(INVERSE_DEPTH_RANGE)
    if ranges is None:
        from edge.depth.hha import HhaRanges

        ranges = HhaRanges()  # what hha() uses when given no ranges
    return dataclasses.asdict(ranges) if dataclasses.is_dataclass(ranges) else dict(ranges)


def depth_noise(name: str) -> Callable | None:
    if name not in NOISES:
        raise ValueError(f"data.noise: unknown noise model {name!r}; choose one of {', '.join(NOISES)}")
    if name == "none":
        return None
    from edge.depth.kinect_noise import kinect_noise

    return lambda depth_m, intrinsics, rng: kinect_noise(depth_m, intrinsics, rng)
