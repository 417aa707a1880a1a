"""Surface normals by a least-squares plane fit in a square window (Gupta et al.).

In each (2R+1)^2 window the reference fits 1/Z = a*u + b*v + c with u = X/Z, v = Y/Z,
i.e. the plane aX + bY + cZ = 1, whose normal is (a, b, c). It sums nine maps over the
window in global image coordinates and solves with the adjugate of the 3x3 normal
matrix. The sums of u^2, u*v, ... then cancel badly and cost nine box filters.

Here the same least-squares problem is solved in window-local pixel offsets
(dx, dy) = (c' - c, r' - r): u = u_c + dx/fx, v = v_r + dy/fy. The fit becomes
1/Z = alpha*dx + beta*dy + gamma with a = fx*alpha, b = fy*beta,
c = gamma - a*u_c - b*v_r. The normal matrix of (dx, dy, 1) holds small integers that
depend only on the validity mask, so it is exact in float32; for a window with every
sample valid it is diagonal and constant, so most pixels need three data sums and a
division. Only windows that are partly empty (holes, image border) take the general
3x3 solve. Mathematically this is the reference's solution; numerically it is better
conditioned. The normal is scaled by the (positive) determinant exactly as the
adjugate solve would, so signs and the "empty window gives NaN" rule carry over.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..frame import Intrinsics


def _box(x: np.ndarray, radius: int) -> np.ndarray:
    k = 2 * radius + 1
    return cv2.boxFilter(x, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)


def _sep(x: np.ndarray, kx: np.ndarray, ky: np.ndarray) -> np.ndarray:
    return cv2.sepFilter2D(x, -1, kx, ky, borderType=cv2.BORDER_CONSTANT)


def plane_normals_raw(z: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics, radius: int,
                      z_points: np.ndarray | None = None):
    """Normals (a, b, c) as three planar float64 HxW arrays, oriented but not normalised.

    z: camera depth (any unit, float64), used where ``valid``; valid: bool HxW;
    z_points: the depth used to orient the normal (defaults to ``z``; the reference keeps
    the unmasked, filled depth here). Normals point away from the camera (n . P >= 0).
    A window without any valid sample gives (0, 0, 0), i.e. NaN once normalised.
    """
    h, w = z.shape
    k = 2 * radius + 1
    m32 = valid.astype(np.float32)
    inv = np.zeros(z.shape, np.float64)
    np.divide(1.0, z, out=inv, where=valid)
    ramp64 = np.arange(-radius, radius + 1, dtype=np.float64)
    ones64 = np.ones(k, np.float64)
    t_1 = _box(inv, radius)
    alpha = _sep(inv, ramp64, ones64)
    beta = _sep(inv, ones64, ramp64)
    s_m = _box(m32, radius)

    full_count = float(k * k)
    s_dd = float(k * (ramp64 @ ramp64))  # sum of dx^2 (= sum of dy^2) over a full window
    # Full window: the normal matrix is diag(s_dd, s_dd, k^2); alpha = t_x / s_dd, etc.
    # Scaled by the positive constant s_dd, the local solution is (t_x, t_y, t_1 * s_dd / k^2),
    # and gamma > 0 there (every sample has Z > 0), so no flip is needed.
    gamma = t_1 * (s_dd / full_count)
    # Running-sum filters leave residues of ~1e-17 in windows without any sample; the
    # reference's sums are exactly 0 there (-> NaN normal), so force them to 0.
    empty = s_m == 0
    np.putmask(alpha, empty, 0.0)
    np.putmask(beta, empty, 0.0)
    np.putmask(gamma, empty, 0.0)
    u_c = (np.arange(w, dtype=np.float64) - intrinsics.cx) / intrinsics.fx
    v_r = (np.arange(h, dtype=np.float64) - intrinsics.cy) / intrinsics.fy

    partial = (s_m > 0) & (s_m < full_count)
    if partial.any():
        rows, cols = np.nonzero(partial)
        ramp32 = ramp64.astype(np.float32)
        ones32 = ones64.astype(np.float32)
        sq32 = ramp32 * ramp32
        # All exact: sums of small integers in float32.
        sxx = _sep(m32, sq32, ones32)[rows, cols].astype(np.float64)
        syy = _sep(m32, ones32, sq32)[rows, cols].astype(np.float64)
        sxy = _sep(m32, ramp32, ramp32)[rows, cols].astype(np.float64)
        sx = _sep(m32, ramp32, ones32)[rows, cols].astype(np.float64)
        sy = _sep(m32, ones32, ramp32)[rows, cols].astype(np.float64)
        sm = s_m[rows, cols].astype(np.float64)
        bx, by, b1 = alpha[rows, cols], beta[rows, cols], t_1[rows, cols]
        # adjugate of [[sxx, sxy, sx], [sxy, syy, sy], [sx, sy, sm]] (symmetric); it scales the
        # solution by the window's determinant (>= 0), as the reference's adjugate solve does.
        c00 = syy * sm - sy * sy
        c01 = sx * sy - sxy * sm
        c02 = sxy * sy - syy * sx
        c11 = sxx * sm - sx * sx
        c12 = sxy * sx - sxx * sy
        c22 = sxx * syy - sxy * sxy
        al = c00 * bx + c01 * by + c02 * b1
        be = c01 * bx + c11 * by + c12 * b1
        ga = c02 * bx + c12 * by + c22 * b1
        # Orientation: the reference flips by sign(n_z), then by sign(n . P) (sign 0 -> +1).
        # n . P = Z * (a*u + b*v + c) = Z * gamma at the window centre, so with Z > 0 the net
        # rule is "flip where gamma < 0"; a point at the origin (Z = 0) keeps sign(n_z).
        zp = (z if z_points is None else z_points)[rows, cols]
        c_p = ga - intrinsics.fx * al * u_c[cols] - intrinsics.fy * be * v_r[rows]
        sign = np.where(np.where(zp > 0, ga < 0, c_p < 0), -1.0, 1.0)
        alpha[rows, cols] = al * sign
        beta[rows, cols] = be * sign
        gamma[rows, cols] = ga * sign

    a = np.multiply(alpha, intrinsics.fx, out=alpha)
    b = np.multiply(beta, intrinsics.fy, out=beta)
    c = gamma - a * u_c[None, :]
    c -= b * v_r[:, None]
    return a, b, c


def plane_normals(z: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics, radius: int,
                  z_points: np.ndarray | None = None) -> np.ndarray:
    """Unit normals (H, W, 3) float64; NaN where the window has no valid sample."""
    a, b, c = plane_normals_raw(z, valid, intrinsics, radius, z_points)
    norm = np.sqrt(a * a + b * b + c * c)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([a / norm, b / norm, c / norm], axis=-1)
