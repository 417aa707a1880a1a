"""The reference HHA written straightforwardly, as the public ports do it (with box filters).

Nine maps u^2, uv, u, v^2, v, 1, uw, vw, w in global image coordinates, box-summed per
window, the 3x3 system solved per pixel with its adjugate, and all ten gravity
iterations run in full. It is the baseline that `arborseg bench hha` measures the fast
path against (in the same run), and a second opinion for the tests.
"""
from __future__ import annotations

import cv2
import numpy as np

from ...frame import Intrinsics
from ..gravity import rotation_to_gravity
from .gravity import gravity_from_normals_reference


def _box(x, r):
    return cv2.boxFilter(x, -1, (2 * r + 1, 2 * r + 1), normalize=False, borderType=cv2.BORDER_CONSTANT)


def collinear_windows(valid: np.ndarray, r: int) -> np.ndarray:
    """Windows whose valid samples are collinear (one sample, a row, column or diagonal line):
    the normal matrix of their pixel offsets (dx, dy, 1) is singular. Integer sums, exact."""
    m = valid.astype(np.float64)
    ramp = np.arange(-r, r + 1, dtype=np.float64)
    ones = np.ones(2 * r + 1)

    def s(kx, ky):
        return np.rint(cv2.sepFilter2D(m, -1, kx, ky, borderType=cv2.BORDER_CONSTANT))

    n, sx, sy = s(ones, ones), s(ramp, ones), s(ones, ramp)
    sxx, syy, sxy = s(ramp * ramp, ones), s(ones, ramp * ramp), s(ramp, ramp)
    det = sxx * (syy * n - sy * sy) - sxy * (sxy * n - sy * sx) + sx * (sxy * sy - syy * sx)
    return (det == 0) & (n > 0)


def normals_baseline(z_cm: np.ndarray, valid: np.ndarray, intr: Intrinsics, r: int) -> np.ndarray:
    h, w = z_cm.shape
    cc, rr = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = np.where(valid, z_cm, np.nan)
    x = (cc - intr.cx) * z / intr.fx
    y = (rr - intr.cy) * z / intr.fy
    u, v, iw = x / z, y / z, 1.0 / z
    maps = [u * u, u * v, u, v * v, v, np.ones_like(u), u * iw, v * iw, iw]
    cnt = _box(valid.astype(np.float64), r)
    s = []
    for m in maps:
        m = np.where(valid, m, 0.0)
        b = _box(m, r)
        b[cnt == 0] = 0.0  # running sums leave residues in empty windows
        s.append(b)
    suu, suv, su, svv, sv, s1, buw, bvw, bw = s
    ata = np.stack([np.stack([suu, suv, su], -1), np.stack([suv, svv, sv], -1), np.stack([su, sv, s1], -1)], -2)
    atb = np.stack([buw, bvw, bw], -1)
    a00, a01, a02 = ata[..., 0, 0], ata[..., 0, 1], ata[..., 0, 2]
    a11, a12, a22 = ata[..., 1, 1], ata[..., 1, 2], ata[..., 2, 2]
    adj = np.stack([
        np.stack([a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11], -1),
        np.stack([a02 * a12 - a01 * a22, a00 * a22 - a02 * a02, a01 * a02 - a00 * a12], -1),
        np.stack([a01 * a12 - a02 * a11, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01], -1),
    ], -2)
    n = np.einsum("...ij,...j->...i", adj, atb)
    n[collinear_windows(valid, r)] = 0.0  # no plane through collinear samples (-> NaN, as empty windows)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    sz = np.where(n[..., 2] < 0, -1.0, 1.0)
    n = n * sz[..., None]
    p = np.stack([(cc - intr.cx) * z_cm / intr.fx, (rr - intr.cy) * z_cm / intr.fy, z_cm], -1)
    sp = np.where(np.sum(n * p, -1) < 0, -1.0, 1.0)
    return n * sp[..., None]


def hha_gupta_baseline(depth_m: np.ndarray, intr: Intrinsics, missing: np.ndarray | None = None,
                       gravity=None) -> np.ndarray:
    d = np.asarray(depth_m, np.float64)
    z_cm = np.where(np.isfinite(d) & (d > 0), d * 100.0, 0.0)
    valid = z_cm > 0
    if missing is not None:
        valid &= ~missing
    if gravity is None:
        n2 = normals_baseline(z_cm, valid, intr, 10).reshape(-1, 3)
        n2 = n2[~np.isnan(n2[:, 0])]
        g = gravity_from_normals_reference(n2.T)
    else:
        g = np.asarray(gravity, np.float64) / np.linalg.norm(gravity)
    n1 = normals_baseline(z_cm, valid, intr, 3)
    ang = np.degrees(np.arccos(np.clip(np.nan_to_num(n1 @ g, nan=-1.0), -1, 1)))
    rg = rotation_to_gravity(g)
    h, w = z_cm.shape
    cc, rr = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    p = np.stack([(cc - intr.cx) * z_cm / intr.fx, (rr - intr.cy) * z_cm / intr.fy, z_cm], -1)
    hh = -(p @ rg)[..., 1]
    y_min = hh.min()
    if y_min > -90:
        y_min = -130.0
    out = np.stack([31000.0 / np.maximum(z_cm, 100.0), hh - y_min, ang + 38.0], -1)
    out = np.floor(out + 0.5)
    return np.clip(np.nan_to_num(out), 0, 255).astype(np.uint8)

