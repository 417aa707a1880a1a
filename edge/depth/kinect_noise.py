"""Kinect v2 (Kinect One) depth noise, as pure numpy functions.

Model: Fankhauser et al., "Kinect v2 for Mobile Robot Navigation: Evaluation and Modeling",
ICAR 2015 (indoor coefficients), plus the missing-data effects a time-of-flight camera shows
and that the Gaussian model leaves out:

- axial noise: sigma_z(z, theta) [mm] = 1.5 - 0.5 z + 0.3 z^2 + 0.1 z^1.5 theta^2 / (pi/2 - theta)^2,
  z in metres, theta the angle between the viewing ray and the surface normal;
- lateral noise: a constant sigma_L in mm on the surface, i.e. sigma_L * fx / z_mm pixels, applied
  as a random pixel shift of where each depth value is read from;
- depth edges: IR shadows (the background just beside a closer object is not lit by the emitter,
  which sits beside the sensor) and flying pixels (edge pixels that mix fore- and background);
- grazing angles: no return when theta exceeds a limit;
- range: no return nearer than ``min_range_m`` or beyond ``max_range_m``.

Each effect has its own switch in :class:`KinectNoiseConfig`. Everything random comes from the
``rng`` argument, so the same seed gives the same noisy frame. Invalid pixels are NaN, as in a
:class:`edge.frame.Frame`. Clean depth is what recordings store; this is applied on the fly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..frame import Intrinsics


@dataclass(frozen=True)
class KinectNoiseConfig:
    axial: bool = True
    lateral: bool = True
    edges: bool = True
    grazing: bool = True
    range_limits: bool = True
    #: lateral sigma on the surface in millimetres (Fankhauser: 1.6 indoor)
    lateral_sigma_mm: float = 1.6
    #: a depth jump larger than this (relative to the nearer depth) is a depth edge
    edge_jump_rel: float = 0.05
    #: probability that a pixel on the far side of a depth edge is lost (IR shadow)
    shadow_drop_p: float = 0.7
    #: emitter-to-sensor baseline in metres; sets the width of the IR shadow in pixels
    shadow_baseline_m: float = 0.02
    #: probability that a pixel on the near side of an edge becomes a flying pixel
    flying_p: float = 0.3
    #: no return beyond this incidence angle (degrees)
    grazing_max_deg: float = 82.0
    min_range_m: float = 0.5
    max_range_m: float = 4.5
    #: cap the angle term: theta above this (degrees) is evaluated at this angle
    theta_cap_deg: float = 85.0

    def validate(self) -> None:
        if self.lateral_sigma_mm < 0:
            raise ValueError(f"lateral_sigma_mm: must be >= 0, got {self.lateral_sigma_mm}")
        for name in ("shadow_drop_p", "flying_p"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"{name}: a probability in [0, 1] is expected, got {v}")
        if not 0 < self.min_range_m < self.max_range_m:
            raise ValueError(f"max_range_m: expected 0 < min_range_m < max_range_m, got {self.min_range_m}, {self.max_range_m}")
        if not 0 < self.grazing_max_deg <= 90:
            raise ValueError(f"grazing_max_deg: expected (0, 90], got {self.grazing_max_deg}")


def axial_sigma_m(z_m: np.ndarray, theta_rad: np.ndarray | float = 0.0, theta_cap_deg: float = 85.0) -> np.ndarray:
    """sigma_z in metres for depth ``z_m`` and incidence angle ``theta_rad`` (Fankhauser 2015, indoor)."""
    # float32 in, float32 out (the replay's hot path); anything else in float64
    dt = np.float32 if np.asarray(z_m).dtype == np.float32 else np.float64
    z = np.asarray(z_m, dtype=dt)
    th = np.minimum(np.abs(np.asarray(theta_rad, dtype=dt)), dt(math.radians(theta_cap_deg)))
    zp = np.maximum(z, dt(0.0))
    mm = dt(1.5) - dt(0.5) * z + dt(0.3) * z * z + dt(0.1) * zp * np.sqrt(zp) * th * th / (dt(math.pi / 2) - th) ** 2
    return mm * dt(1e-3)


def lateral_sigma_px(z_m: np.ndarray, fx: float, sigma_mm: float = 1.6) -> np.ndarray:
    """The lateral sigma in pixels: sigma_L on the surface seen from depth z."""
    return sigma_mm * 1e-3 * fx / np.maximum(np.asarray(z_m, dtype=np.float64), 1e-6)


def incidence_cos(depth_m: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """cos(theta) between viewing ray and surface normal, from depth gradients (NaN where unknown).

    The normal is the cross product of the back-projected points' derivatives along the image rows
    and columns; cos(theta) = |n . p| / (|n| |p|), p the point itself (the ray's direction). Float32:
    the noise it steers is a few millimetres.
    """
    h, w = depth_m.shape
    z = np.asarray(depth_m, dtype=np.float32)
    u = ((np.arange(w, dtype=np.float32) - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx))[None, :]
    v = ((np.arange(h, dtype=np.float32) - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy))[:, None]
    x, y = z * u, z * v
    xu, yu, zu = (np.gradient(c, axis=1) for c in (x, y, z))
    xv, yv, zv = (np.gradient(c, axis=0) for c in (x, y, z))
    nx = yu * zv - zu * yv
    ny = zu * xv - xu * zv
    nz = xu * yv - yu * xv
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        dot = np.abs(nx * x + ny * y + nz * z)
        norm = np.sqrt((nx * nx + ny * ny + nz * nz) * (x * x + y * y + z * z))
        c = dot / np.maximum(norm, np.float32(1e-30))
    return np.where(np.isfinite(c) & (norm > 0), np.clip(c, 0.0, 1.0), np.nan).astype(np.float32)


def _edge_masks(z: np.ndarray, jump_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """(near side, far side) of depth edges: pixels with a 4-neighbour much farther / nearer."""
    near = np.zeros(z.shape, bool)
    far = np.zeros(z.shape, bool)
    zz = np.where(np.isfinite(z), z, np.inf)  # a hole or the sky counts as far away
    for axis in (0, 1):
        for shift in (1, -1):
            nb = np.roll(zz, shift, axis=axis)
            # the rolled-in border row/column compares with itself: no edge there
            idx = [slice(None)] * 2
            idx[axis] = 0 if shift == 1 else -1
            nb[tuple(idx)] = zz[tuple(idx)]
            with np.errstate(invalid="ignore"):
                near |= nb > zz * (1 + jump_rel)
                far |= zz > nb * (1 + jump_rel)
    return near & np.isfinite(z), far & np.isfinite(z)


def _ir_shadow(z: np.ndarray, fx: float, baseline_m: float, jump_rel: float) -> np.ndarray:
    """Pixels of the background hidden from the emitter by a closer surface to their left.

    Disparity between emitter and sensor is baseline * fx * (1/z_near - 1/z_far) pixels: the
    shadow behind a near twig is wider than behind a distant trunk. Worked in inverse depth
    (a hole or the sky is 0: infinitely far).
    """
    h, w = z.shape
    with np.errstate(divide="ignore"):
        inv = np.where(np.isfinite(z) & (z > 0), 1.0 / z, 0.0).astype(np.float32)
    bfx = np.float32(baseline_m * fx)
    farther = inv * np.float32(1 + jump_rel)  # a pixel is behind the occluder if occ_inv > this
    shadow = np.zeros(z.shape, bool)
    max_px = int(math.ceil(baseline_m * fx / 0.5)) + 1  # widest shadow: an occluder at 0.5 m
    for k in range(1, min(max_px, w)):
        occ = inv[:, :-k]
        shadow[:, k:] |= (occ > farther[:, k:]) & (bfx * (occ - inv[:, k:]) >= k)
    return shadow & np.isfinite(z)


def kinect_noise(
    depth_m: np.ndarray,
    intrinsics: Intrinsics,
    rng: np.random.Generator,
    *,
    config: KinectNoiseConfig = KinectNoiseConfig(),
    cos_theta: np.ndarray | None = None,
) -> np.ndarray:
    """Noisy float32 depth (NaN = no return) from clean camera-z depth in metres.

    ``cos_theta`` (cosine of the incidence angle per pixel) is computed from the depth when not
    given. The draws from ``rng`` do not depend on which effects are on, so switching one effect
    off leaves the others' noise unchanged for the same seed.
    """
    z = np.asarray(depth_m, dtype=np.float32)
    if z.ndim != 2 or z.shape != intrinsics.shape:
        raise ValueError(f"depth: expected {intrinsics.height}x{intrinsics.width} (HxW) float metres, got shape {z.shape}")
    cfg = config
    h, w = z.shape
    # fixed draw order, independent of the switches (determinism per seed and per effect)
    g_axial = rng.standard_normal(z.shape, dtype=np.float32)
    g_lat = rng.standard_normal((2, h, w), dtype=np.float32)
    u_shadow = rng.random(z.shape, dtype=np.float32)
    u_fly = rng.random(z.shape, dtype=np.float32)
    u_mix = rng.random(z.shape, dtype=np.float32)

    if cos_theta is None and (cfg.axial or cfg.grazing):
        cos_theta = incidence_cos(z, intrinsics)
    theta = None
    if cos_theta is not None:
        theta = np.arccos(np.clip(np.nan_to_num(np.asarray(cos_theta, np.float32), nan=1.0), 0.0, 1.0))

    out = z.copy()
    src = z
    if cfg.lateral and cfg.lateral_sigma_mm > 0:
        sig = (cfg.lateral_sigma_mm * 1e-3 * intrinsics.fx) / np.where(np.isfinite(z) & (z > 1e-6), z, np.float32(1.0))
        uu = np.arange(w, dtype=np.float32)[None, :]
        vv = np.arange(h, dtype=np.float32)[:, None]
        su = np.clip(np.rint(uu + g_lat[0] * sig), 0, w - 1).astype(np.intp)
        sv = np.clip(np.rint(vv + g_lat[1] * sig), 0, h - 1).astype(np.intp)
        out = z[sv, su]
        src = out
        if theta is not None:
            theta = theta[sv, su]
    if cfg.axial:
        sigma = axial_sigma_m(np.where(np.isfinite(src), src, 0.0), 0.0 if theta is None else theta, cfg.theta_cap_deg)
        out = (src + g_axial * sigma).astype(np.float32)
    if cfg.edges:
        near, far = _edge_masks(src, cfg.edge_jump_rel)
        shadow = _ir_shadow(src, intrinsics.fx, cfg.shadow_baseline_m, cfg.edge_jump_rel)
        out = np.where((far | shadow) & (u_shadow < cfg.shadow_drop_p), np.nan, out)
        # flying pixels: a mix of this depth and the farthest valid 4-neighbour
        zz = np.where(np.isfinite(src), src, -np.inf)
        nb_max = np.maximum.reduce([np.roll(zz, 1, 0), np.roll(zz, -1, 0), np.roll(zz, 1, 1), np.roll(zz, -1, 1)])
        fly = near & (u_fly < cfg.flying_p) & np.isfinite(nb_max)
        mixed = src + u_mix * (nb_max - src)
        out = np.where(fly, mixed, out)
    if cfg.grazing and theta is not None:
        out = np.where(theta > math.radians(cfg.grazing_max_deg), np.nan, out)
    if cfg.range_limits:
        with np.errstate(invalid="ignore"):
            out = np.where((src < cfg.min_range_m) | (src > cfg.max_range_m), np.nan, out)
    return np.asarray(out, dtype=np.float32)
