"""An analytic test scene, ray-cast exactly in numpy: ground, sky, a trunk, branches, a crown.

It needs no GPU, no renderer and no data files, so tests, benchmarks and the first demo
can run anywhere. Depth and labels are exact (closed-form intersections). The realistic
training data comes from sim_sources; this is the hardware- and renderer-free stand-in.

World frame: z up, ground at z = 0, trunk along the z axis.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .frame import Intrinsics

GROUND, SKY, TRUNK, BRANCH, TWIG, LEAF = range(6)


@dataclass(frozen=True)
class Cylinder:
    base: tuple[float, float, float]
    axis: tuple[float, float, float]  # unit
    length: float
    radius: float
    label: int


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    label: int


def default_tree() -> list:
    parts: list = [Cylinder((0, 0, 0), (0, 0, 1), 3.2, 0.16, TRUNK)]
    for k, (az, el, z0) in enumerate([(0.3, 0.7, 1.6), (2.4, 0.6, 2.0), (4.3, 0.8, 2.4)]):
        ax = (math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el))
        parts.append(Cylinder((0, 0, z0), ax, 1.4, 0.06, BRANCH))
        tip = tuple(np.add((0, 0, z0), np.multiply(ax, 1.4)))
        tw = (math.cos(az + 0.8) * 0.7, math.sin(az + 0.8) * 0.7, 0.7)
        n = math.sqrt(sum(c * c for c in tw))
        parts.append(Cylinder(tip, tuple(c / n for c in tw), 0.6, 0.02, TWIG))
    parts.append(Sphere((0.0, 0.0, 4.0), 1.3, LEAF))
    parts.append(Sphere((0.9, 0.4, 3.3), 0.7, LEAF))
    return parts


def camera_pose(distance: float, azimuth: float, height: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world 4x4 for a camera on a circle around the trunk, looking at it.

    pitch > 0 tilts the optical axis down (towards the ground); roll turns the camera about its axis.
    """
    pos = np.array([distance * math.cos(azimuth), distance * math.sin(azimuth), height])
    fwd = np.array([-math.cos(azimuth), -math.sin(azimuth), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    r = np.stack([right, down, fwd], axis=1)  # columns = camera axes in world
    cp, sp = math.cos(pitch), math.sin(pitch)
    # pitch: rotate about camera x; positive pitch looks down (forward gains +y_cam, i.e. -z world)
    rx = np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])
    cr, sr = math.cos(roll), math.sin(roll)
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = r @ rx @ rz
    pose[:3, 3] = pos
    return pose


def _ray_dirs(intr: Intrinsics) -> np.ndarray:
    u = np.arange(intr.width, dtype=np.float64)
    v = np.arange(intr.height, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    return np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1)


def _hit_cylinder(o, d, c: Cylinder):
    a = np.asarray(c.axis)
    b = np.asarray(c.base)
    oc = o - b
    d_perp = d - (d @ a)[..., None] * a
    oc_perp = oc - (oc @ a) * a
    A = np.einsum("...i,...i->...", d_perp, d_perp)
    B = 2 * (d_perp @ oc_perp)
    C = oc_perp @ oc_perp - c.radius**2
    disc = B * B - 4 * A * C
    t = np.full(A.shape, np.inf)
    ok = (disc >= 0) & (A > 1e-15)
    sq = np.sqrt(np.where(ok, disc, 0))
    for sign in (-1, 1):
        tc = np.where(ok, (-B + sign * sq) / np.where(ok, 2 * A, 1), np.inf)
        s = (oc @ a) + tc * (d @ a)
        good = ok & (tc > 1e-6) & (s >= 0) & (s <= c.length) & (tc < t)
        t = np.where(good, tc, t)
    return t


def _hit_sphere(o, d, s: Sphere):
    oc = o - np.asarray(s.center)
    A = np.einsum("...i,...i->...", d, d)
    B = 2 * (d @ oc)
    C = oc @ oc - s.radius**2
    disc = B * B - 4 * A * C
    ok = disc >= 0
    sq = np.sqrt(np.where(ok, disc, 0))
    t0 = (-B - sq) / (2 * A)
    t1 = (-B + sq) / (2 * A)
    t = np.where(ok & (t0 > 1e-6), t0, np.where(ok & (t1 > 1e-6), t1, np.inf))
    return t


def render(intr: Intrinsics, pose: np.ndarray, parts: list | None = None, max_range: float = 12.0):
    """Ray-cast the scene. Returns rgb uint8 HxWx3, depth float32 (camera z, NaN = none), labels uint8."""
    parts = default_tree() if parts is None else parts
    dirs_cam = _ray_dirs(intr)  # z component 1, so t along it is camera z
    R = pose[:3, :3]
    o = pose[:3, 3]
    d = dirs_cam @ R.T
    best = np.full(intr.shape, np.inf)
    label = np.full(intr.shape, SKY, np.uint8)
    # ground
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(d[..., 2] < -1e-12, -o[2] / d[..., 2], np.inf)
    best, label = np.where(tg < best, tg, best), np.where(tg < best, GROUND, label).astype(np.uint8)
    for p in parts:
        t = _hit_cylinder(o, d, p) if isinstance(p, Cylinder) else _hit_sphere(o, d, p)
        closer = t < best
        best = np.where(closer, t, best)
        label = np.where(closer, p.label, label).astype(np.uint8)
    far = best > max_range
    label[far & (label == GROUND)] = SKY  # the horizon: ground beyond range reads as sky
    depth = np.where(far | ~np.isfinite(best), np.nan, best).astype(np.float32)
    label[np.isnan(depth)] = SKY
    pts = o + d * np.where(np.isfinite(best), best, 0)[..., None]
    rgb = _shade(label, pts, depth)
    return rgb, depth, label


_BASE = {
    GROUND: (96, 112, 64),
    SKY: (150, 190, 235),
    TRUNK: (92, 64, 44),
    BRANCH: (110, 80, 55),
    TWIG: (125, 95, 65),
    LEAF: (52, 120, 40),
}


def _shade(label, pts, depth):
    h, w = label.shape
    rgb = np.zeros((h, w, 3), np.float32)
    for k, c in _BASE.items():
        rgb[label == k] = c
    # deterministic texture from world position, so the same point looks the same from any view
    tex = np.sin(pts[..., 0] * 7.1) * np.sin(pts[..., 1] * 6.3) * np.sin(pts[..., 2] * 5.7)
    solid = label != SKY
    rgb[solid] *= (0.85 + 0.15 * tex[solid])[:, None]
    rows = np.linspace(1.0, 0.8, h, dtype=np.float32)[:, None]
    sky = label == SKY
    rgb[sky] *= np.broadcast_to(rows, (h, w))[sky][:, None]
    return np.clip(rgb, 0, 255).astype(np.uint8)


def gravity_in_camera(pose: np.ndarray) -> np.ndarray:
    """World down (0, 0, -1) expressed in the camera frame."""
    return pose[:3, :3].T @ np.array([0.0, 0.0, -1.0])
