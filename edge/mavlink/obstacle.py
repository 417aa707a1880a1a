"""Obstacle sectors for MAVLink OBSTACLE_DISTANCE from a depth image and its labels.

Geometry: the camera's horizontal field of view is cut into ``n`` equal angular sectors.
A pixel column u looks along the horizontal angle atan((u - cx) / fx), positive to the
right, which is clockwise seen from above, the sense of MAVLink's ``angle_offset``
(MAV_FRAME_BODY_FRD: 0 = forward, positive = clockwise). The field of view runs from the
left edge of column 0 (u = -0.5) to the right edge of column W-1 (u = W-0.5).

ArduPilot (AP_Proximity_MAV) places element j at ``j * increment + angle_offset`` and
treats that as the sector's middle, so angle_offset is the centre of sector 0 plus the
mounting yaw.

Distances are a robust minimum: the ``lower`` order statistic at a low percentile of
the obstacle-class pixels in a vertical band, so a few stray pixels (flying pixels at
depth edges, mislabelled specks) cannot fake an obstacle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..frame import Intrinsics

UINT16_MAX = 65535
#: OBSTACLE_DISTANCE always carries 72 distances
N_DISTANCES = 72
CM_SLACK = 1e-3
#: MAV_FRAME_BODY_FRD
MAV_FRAME_BODY_FRD = 12
#: class ids of the obstacle classes, per class table (edge.classes)
WOOD_IDS = {"tree6": (2, 3, 4), "tree4": (2,)}
LEAF_IDS = {"tree6": (5,), "tree4": (3,)}


@dataclass(frozen=True)
class SectorGeometry:
    n: int
    #: degrees per sector (OBSTACLE_DISTANCE.increment_f)
    increment_deg: float
    #: body-frame angle of sector 0's centre, degrees, clockwise (OBSTACLE_DISTANCE.angle_offset)
    angle_offset_deg: float
    #: sector index of every pixel column, int array of length W
    column_sector: np.ndarray

    def sector_angle_deg(self, j: int) -> float:
        """Body-frame angle of sector j's centre."""
        return self.angle_offset_deg + j * self.increment_deg

    def forward_sector(self) -> int | None:
        """The sector that contains body angle 0 (straight ahead), or None if outside the view."""
        left = self.angle_offset_deg - self.increment_deg / 2
        j = math.floor((0.0 - left) / self.increment_deg)
        return j if 0 <= j < self.n else None


def sector_geometry(intr: Intrinsics, n: int, mounting_yaw_deg: float = 0.0) -> SectorGeometry:
    """Sectors spanning the horizontal field of view of ``intr``, turned by the mounting yaw."""
    if not 1 <= n <= N_DISTANCES:
        raise ValueError(f"sectors: expected 1..{N_DISTANCES}, got {n}")
    left = math.degrees(math.atan((-0.5 - intr.cx) / intr.fx))
    right = math.degrees(math.atan((intr.width - 0.5 - intr.cx) / intr.fx))
    inc = (right - left) / n
    u = np.arange(intr.width, dtype=np.float64)
    col_angle = np.degrees(np.arctan((u - intr.cx) / intr.fx))
    col_sector = np.clip(np.floor((col_angle - left) / inc), 0, n - 1).astype(np.intp)
    return SectorGeometry(n=n, increment_deg=inc, angle_offset_deg=mounting_yaw_deg + left + inc / 2,
                          column_sector=col_sector)


def band_rows(height: int, band: tuple[float, float]) -> tuple[int, int]:
    """Rows [r0, r1) of a vertical band given as fractions of the image height (0 = top)."""
    top, bottom = band
    if not 0.0 <= top < bottom <= 1.0:
        raise ValueError(f"band: expected 0 <= top < bottom <= 1, got {list(band)}")
    r0 = int(math.floor(top * height))
    r1 = max(r0 + 1, int(math.ceil(bottom * height)))
    return r0, min(r1, height)


def sector_distances(
    depth: np.ndarray,
    labels: np.ndarray,
    intr: Intrinsics,
    geom: SectorGeometry,
    obstacle_ids: tuple[int, ...],
    band: tuple[float, float] = (0.25, 0.75),
    percentile: float = 5.0,
    min_pixels: int = 4,
    metric: str = "depth",
) -> tuple[np.ndarray, np.ndarray]:
    """Robust minimum distance (metres) of obstacle pixels per sector.

    Returns (distance, seen): distance[j] is NaN where sector j has fewer than
    ``min_pixels`` obstacle pixels with valid depth in the band; seen[j] is True where the
    sector has at least one valid depth pixel in the band (any class), i.e. it was looked at.

    metric "depth" uses camera z (what the depth image holds; never farther than the
    true range, so it errs on the safe side); "range" uses the horizontal distance
    sqrt(x^2 + z^2) = z * sqrt(1 + ((u - cx) / fx)^2).
    """
    h, w = intr.shape
    if depth.shape != (h, w) or labels.shape != (h, w):
        raise ValueError(f"depth {depth.shape} and labels {labels.shape} must both be {h}x{w} (HxW)")
    if metric not in ("depth", "range"):
        raise ValueError(f"metric: expected 'depth' or 'range', got {metric!r}")
    if not 0.0 <= percentile <= 100.0:
        raise ValueError(f"percentile: expected 0..100, got {percentile}")
    r0, r1 = band_rows(h, band)
    z = np.asarray(depth[r0:r1], dtype=np.float32)
    lab = labels[r0:r1]
    valid = np.isfinite(z) & (z > 0)
    sec = np.broadcast_to(geom.column_sector, z.shape)
    seen = np.bincount(sec[valid], minlength=geom.n) > 0
    hit = valid & np.isin(lab, np.asarray(obstacle_ids, dtype=np.uint8))
    dist = np.full(geom.n, np.nan)
    if not hit.any():
        return dist, seen
    d = z.astype(np.float64)
    if metric == "range":
        xn = (np.arange(w, dtype=np.float64) - intr.cx) / intr.fx
        d = d * np.sqrt(1.0 + xn * xn)[None, :]
    vals, secs = d[hit], sec[hit]
    order = np.lexsort((vals, secs))  # by sector, then by distance
    vals, secs = vals[order], secs[order]
    counts = np.bincount(secs, minlength=geom.n)
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    ok = counts >= max(1, min_pixels)
    k = np.floor(percentile / 100.0 * (counts - 1)).astype(np.intp)  # the 'lower' order statistic
    idx = starts + np.clip(k, 0, None)
    dist[ok] = vals[idx[ok]]
    return dist, seen


def encode_distances(
    dist_m: np.ndarray,
    seen: np.ndarray,
    min_distance_cm: int,
    max_distance_cm: int,
    clear_value: str = "max_plus_one",
) -> list[int]:
    """The 72 uint16 centimetre values of OBSTACLE_DISTANCE.distances.

    - an obstacle: floor(cm), clamped up to min_distance (ArduPilot ignores values below
      min_distance, and an obstacle that close must not vanish);
    - looked at, nothing (or nothing nearer than max_distance): max_distance + 1
      ("no obstacle" in common.xml; PX4 reads UINT16_MAX as "no data" and would block
      that direction), or UINT16_MAX with clear_value = "uint16_max";
    - not looked at (no valid depth, or beyond the sectors in use): UINT16_MAX.
    """
    if not 0 < min_distance_cm < max_distance_cm < UINT16_MAX - 1:
        raise ValueError(f"min/max distance: expected 0 < min < max < {UINT16_MAX - 1} cm, "
                         f"got {min_distance_cm}, {max_distance_cm}")
    if clear_value not in ("max_plus_one", "uint16_max"):
        raise ValueError(f"clear_value: expected 'max_plus_one' or 'uint16_max', got {clear_value!r}")
    clear = max_distance_cm + 1 if clear_value == "max_plus_one" else UINT16_MAX
    out = [UINT16_MAX] * N_DISTANCES
    for j, (d, s) in enumerate(zip(dist_m, seen)):
        if np.isfinite(d):
            # depth is float32 (1.8 m is 1.79999995): a 1e-3 cm slack keeps whole
            # centimetres whole; the bias (10 micrometres) is far below the sensor noise
            cm = int(math.floor(d * 100.0 + CM_SLACK))
            out[j] = clear if cm > max_distance_cm else max(cm, min_distance_cm)
        elif s:
            out[j] = clear
    return out


@dataclass(frozen=True)
class ObstacleDistance:
    """The fields of one OBSTACLE_DISTANCE message (pymavlink's obstacle_distance_encode)."""

    time_usec: int
    sensor_type: int
    distances: list[int]
    increment: int
    min_distance: int
    max_distance: int
    increment_f: float
    angle_offset: float
    frame: int = MAV_FRAME_BODY_FRD

    def to_dict(self) -> dict:
        return dict(time_usec=self.time_usec, sensor_type=self.sensor_type, distances=list(self.distances),
                    increment=self.increment, min_distance=self.min_distance, max_distance=self.max_distance,
                    increment_f=self.increment_f, angle_offset=self.angle_offset, frame=self.frame)


def obstacle_message(
    time_usec: int,
    geom: SectorGeometry,
    distances: list[int],
    min_distance_cm: int,
    max_distance_cm: int,
    sensor_type: int = 0,
) -> ObstacleDistance:
    """Fill the message: increment_f carries the true angle; the integer increment is its
    ceiling (never 0), for receivers that only read the old field."""
    return ObstacleDistance(
        time_usec=int(time_usec), sensor_type=sensor_type, distances=list(distances),
        increment=max(1, int(math.ceil(geom.increment_deg))), min_distance=min_distance_cm,
        max_distance=max_distance_cm, increment_f=float(geom.increment_deg),
        angle_offset=float(geom.angle_offset_deg), frame=MAV_FRAME_BODY_FRD,
    )
