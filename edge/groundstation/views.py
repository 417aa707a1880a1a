"""What the live page draws, computed from decoded samples (pure numpy; no zenoh, no HTTP).

- ``palette_of``: the RGB per class id that the legend and the label view use: the one the
  edge's info document announces, else the class table named in the attachment;
- ``labels_rgba``: class colours, void (and unknown ids) transparent, so the page can lay
  the labels over the color image at any opacity;
- ``depth_rgb``: depth in millimetres as a colour ramp, near warm, far cold, 0 black;
- ``mavlink_hint``: the OBSTACLE_DISTANCE sectors and leaf/wood fractions that the
  mavlink sink computes for a frame, recomputed here from its labels and depth with the
  sink's default settings (edge.stages.mavlink_sink.MavlinkConfig).
"""
from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from ..classes import SIX, TABLES, VOID
from ..frame import FrameError, Intrinsics
from ..mavlink import leafgrid, obstacle
from ..stages.mavlink_sink import MavlinkConfig

#: depth beyond this is drawn as the far end of the ramp (metres)
DEPTH_RAMP_MAX_M = 20.0


def table_of(classes_id: str):
    """The class table of an attachment's ``classes`` (e.g. tree6/v1); tree6 when unknown."""
    return TABLES.get(str(classes_id).split("/")[0], SIX)


def palette_of(info: dict | None, classes_id: str) -> tuple[list[str], list[list[int]]]:
    """(names, palette) for the legend and the label colours.

    The info document's table is used when it is well formed (names and palette of equal
    length, at most 255 entries, RGB values 0..255); anything else falls back to the table
    of the attachment, so a malformed info reply cannot break the page.
    """
    table = table_of(classes_id)
    fallback = (list(table.names), [list(c) for c in table.palette])
    if not isinstance(info, dict):
        return fallback
    classes = info.get("classes")
    if not isinstance(classes, dict):
        return fallback
    names, palette = classes.get("names"), classes.get("palette")
    if not (isinstance(names, list) and isinstance(palette, list) and 0 < len(names) == len(palette) < VOID):
        return fallback
    ok_names = all(isinstance(n, str) and 0 < len(n) <= 64 for n in names)
    ok_colours = all(isinstance(c, list) and len(c) == 3 and all(type(v) is int and 0 <= v <= 255 for v in c)
                     for c in palette)
    return (list(names), [list(c) for c in palette]) if ok_names and ok_colours else fallback


def labels_rgba(labels: np.ndarray, palette: list[list[int]]) -> np.ndarray:
    """HxWx4 uint8: the palette colour of each class id, alpha 255; ids without a colour alpha 0."""
    lut = np.zeros((256, 4), np.uint8)
    lut[: len(palette), :3] = np.asarray(palette, np.uint8).reshape(-1, 3)
    lut[: len(palette), 3] = 255
    return np.take(lut, labels, axis=0)


def depth_range_mm(depth_mm: np.ndarray) -> tuple[int, int] | None:
    """The 2nd..98th percentile of the valid depth, the span the ramp stretches over (None: no depth)."""
    valid = depth_mm[depth_mm > 0]
    if valid.size == 0:
        return None
    lo, hi = np.percentile(valid, [2, 98])
    lo = int(lo)
    hi = int(min(max(hi, lo + 1), DEPTH_RAMP_MAX_M * 1000))
    return lo, max(hi, lo + 1)


def depth_rgb(depth_mm: np.ndarray, span_mm: tuple[int, int] | None) -> np.ndarray:
    """HxWx3 uint8 RGB: depth on the turbo ramp over ``span_mm`` (near red, far blue); 0 is black."""
    if span_mm is None:
        return np.zeros(depth_mm.shape + (3,), np.uint8)
    lo, hi = span_mm
    t = (np.clip(depth_mm.astype(np.float32), lo, hi) - lo) / float(hi - lo)
    idx = np.rint(255.0 * (1.0 - t)).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(idx, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[depth_mm == 0] = 0
    return rgb


def intrinsics_of(info: dict | None, shape: tuple[int, int]) -> Intrinsics | None:
    """The pinhole intrinsics of the info document, if well formed and of this HxW."""
    intr = info.get("intrinsics") if isinstance(info, dict) else None
    if not isinstance(intr, dict):
        return None
    try:
        got = Intrinsics(fx=float(intr["fx"]), fy=float(intr["fy"]), cx=float(intr["cx"]), cy=float(intr["cy"]),
                         width=int(intr["width"]), height=int(intr["height"]))
    except (KeyError, TypeError, ValueError, OverflowError, FrameError):
        return None
    if not all(math.isfinite(v) for v in (got.fx, got.fy, got.cx, got.cy)) or got.shape != tuple(shape):
        return None
    return got


def mavlink_hint(labels: np.ndarray, depth_mm: np.ndarray, intr: Intrinsics, classes_id: str,
                 cfg: MavlinkConfig | None = None) -> dict[str, Any]:
    """The obstacle sectors and fractions the mavlink sink would send for this frame.

    Per sector: its centre angle (degrees, clockwise from forward), the OBSTACLE_DISTANCE
    value in cm, and its meaning: ``obstacle`` (distance_m set), ``clear`` (looked at,
    nothing within max_distance) or ``unknown`` (no valid depth in the band).
    """
    cfg = cfg or MavlinkConfig()
    name = table_of(classes_id).name
    wood, leaf = obstacle.WOOD_IDS.get(name, obstacle.WOOD_IDS["tree6"]), obstacle.LEAF_IDS.get(name, obstacle.LEAF_IDS["tree6"])
    ids = wood + leaf if cfg.obstacles == "wood+leaf" else wood
    geom = obstacle.sector_geometry(intr, cfg.sectors, cfg.mounting_yaw_deg)
    depth_m = depth_mm.astype(np.float32) / 1000.0
    dist, seen = obstacle.sector_distances(depth_m, labels, intr, geom, ids, band=tuple(cfg.band),
                                           percentile=cfg.percentile, min_pixels=cfg.min_pixels, metric=cfg.metric)
    lo, hi = int(round(cfg.min_distance_m * 100)), int(round(cfg.max_distance_m * 100))
    cm = obstacle.encode_distances(dist, seen, lo, hi, clear_value=cfg.clear_value)[: geom.n]
    sectors = []
    for j, v in enumerate(cm):
        kind = "unknown" if v == obstacle.UINT16_MAX else ("clear" if v > hi else "obstacle")
        sectors.append({"angle_deg": geom.sector_angle_deg(j), "cm": v, "state": kind,
                        "distance_m": v / 100.0 if kind == "obstacle" else None})
    leaf_frac, wood_frac = leafgrid.frame_fractions(labels, wood, leaf)
    return {
        "sectors": sectors, "increment_deg": geom.increment_deg, "min_distance_m": cfg.min_distance_m,
        "max_distance_m": cfg.max_distance_m, "obstacles": cfg.obstacles,
        "leaf_frac": None if math.isnan(leaf_frac) else leaf_frac,
        "wood_frac": None if math.isnan(wood_frac) else wood_frac,
    }


def encode_png_rgba(rgba: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError(f"PNG encoding failed for {rgba.shape}")
    return buf.tobytes()


def encode_png_rgb(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError(f"PNG encoding failed for {rgb.shape}")
    return buf.tobytes()
