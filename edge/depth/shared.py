"""What every depth module shares: the HHA constants, the training ranges and the input checks.

A leaf: it imports no other module of edge.depth, and each of them may import it.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping

import numpy as np

from ..frame import FrameError, Intrinsics, check_shape
from ..frame import check_depth_array as check_frame_depth_array
from ..frame import check_gravity, unit_vector3  # noqa: F401 - the frame's checks, offered here with the rest

ENCODINGS = ("gupta", "normalized", "ha")
ANGLE_RADIUS = 3  # 7x7 window for the angle channel
GRAVITY_RADIUS = 10  # 21x21 window for the gravity estimate
FLOOR_FALLBACK_CM = (-90.0, -130.0)  # lowest point above -90 cm -> assume a floor at -130 cm
MIN_GRAVITY_NORMALS = 500
#: median valid depth beyond this is not metres (a depth camera does not see 150 m)
PLAUSIBLE_MEDIAN_M = 150.0
#: what HHA and the cleanup accept as depth (the frame itself carries float32)
DEPTH_DTYPES = (np.float32, np.float64)
#: the smallest image side HHA is computed for (a 1-pixel side has no neighbourhood to fit)
MIN_SIDE = 2

#: the gravity scheme: thresholds of its two stages, iterations per stage, and where it starts
STAGES_DEG = (45.0, 15.0)
ITERATIONS = 5
DOWN = np.array([0.0, 1.0, 0.0])
#: how far g may move before every normal is classified again (see edge.depth.gravity)
GRAVITY_BAND = 0.03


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


def floor_or_fallback(lowest_cm: float) -> float:
    """The floor height (cm, camera frame) for the lowest point: a lowest point above -90 cm
    means no floor was seen, so the reference assumes one at -130 cm."""
    return FLOOR_FALLBACK_CM[1] if lowest_cm > FLOOR_FALLBACK_CM[0] else lowest_cm


def check_depth_array(depth_m: Any, where: str = "depth") -> np.ndarray:
    """A float32 or float64 HxW array (metres), returned as it is."""
    return check_frame_depth_array(depth_m, where, DEPTH_DTYPES)


def check_depth(depth_m: Any, intrinsics: Intrinsics, where: str = "depth") -> np.ndarray:
    """Type, shape, size and unit checks for HHA; returns the array itself (float32 or float64)."""
    check_depth_array(depth_m, where)
    check_shape(depth_m, intrinsics.shape, where, " to match the intrinsics")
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


def check_missing(missing: Any, shape: tuple[int, int]) -> np.ndarray | None:
    """The mask of filled-in pixels as bool, or None."""
    if missing is None:
        return None
    if not isinstance(missing, np.ndarray) or missing.shape != shape:
        got = missing.shape if isinstance(missing, np.ndarray) else type(missing).__name__
        raise FrameError(f"missing: expected a bool mask of {shape[0]}x{shape[1]} (HxW), got {got}")
    return missing.astype(bool, copy=False)
