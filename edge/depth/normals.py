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

from dataclasses import dataclass

import cv2
import numpy as np

from ..frame import Intrinsics


def _box(x: np.ndarray, radius: int) -> np.ndarray:
    k = 2 * radius + 1
    return cv2.boxFilter(x, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)


def _sep(x: np.ndarray, kx: np.ndarray, ky: np.ndarray, ddepth: int = -1) -> np.ndarray:
    return cv2.sepFilter2D(x, ddepth, kx, ky, borderType=cv2.BORDER_CONSTANT)


def local_plane_fit(inv: np.ndarray, valid: np.ndarray, radius: int, centre_filled: np.ndarray,
                    u_c: np.ndarray, v_r: np.ndarray, fx: float, fy: float):
    """The window-local fit 1/Z = alpha*dx + beta*dy + gamma, oriented away from the camera.

    inv: 1/Z where valid, 0 elsewhere (float64 for the exact path, float32 for the fast
    one; the result has its dtype); valid: bool; centre_filled: bool, where the point used
    for orientation has Z > 0; u_c, v_r: (c - cx)/fx per column, (r - cy)/fy per row.
    Returns (alpha, beta, gamma), each scaled by a positive per-window factor (the
    adjugate's determinant up to a constant); (0, 0, 0) for a window without samples.
    """
    dtype = inv.dtype
    k = 2 * radius + 1
    ramp = np.arange(-radius, radius + 1, dtype=dtype)
    ones = np.ones(k, dtype)
    if dtype == np.float64:
        t_1 = _box(inv, radius)
    else:  # float32: direct sums are as fast as running sums here and leave no residues
        t_1 = _sep(inv, ones, ones)
    alpha = _sep(inv, ramp, ones)
    beta = _sep(inv, ones, ramp)
    m8 = np.ascontiguousarray(valid, bool).view(np.uint8)
    ones32 = np.ones(k, np.float32)
    s_m = _sep(m8, ones32, ones32, cv2.CV_32F)  # exact: sums of 0/1

    full_count = float(k * k)
    s_dd = float(k * (ramp.astype(np.float64) @ ramp.astype(np.float64)))  # sum of dx^2 over a full window
    # Full window: the normal matrix is diag(s_dd, s_dd, k^2); alpha = t_x / s_dd, etc.
    # Scaled by the positive constant s_dd, the local solution is (t_x, t_y, t_1 * s_dd / k^2),
    # and gamma > 0 there (every sample has Z > 0), so no flip is needed.
    gamma = t_1 * dtype.type(s_dd / full_count)
    if dtype == np.float64:
        # Running-sum filters leave residues of ~1e-17 in windows without any sample; the
        # reference's sums are exactly 0 there (-> NaN normal), so force them to 0. (The
        # float32 path's direct sums of zeros are exactly 0 already.)
        empty = s_m == 0
        np.putmask(alpha, empty, 0.0)
        np.putmask(beta, empty, 0.0)
        np.putmask(gamma, empty, 0.0)

    # Windows that are partly empty (holes, the image border) take the general 3x3 solve,
    # on the gathered pixels only (flat indices into C-contiguous arrays).
    idx = np.flatnonzero((s_m > 0) & (s_m < full_count))
    if idx.size:
        ramp32 = ramp.astype(np.float32)
        sq32 = ramp32 * ramp32

        def moment(kx, ky):  # all exact: sums of small integers in float32
            return _sep(m8, kx, ky, cv2.CV_32F).ravel()[idx].astype(np.float64)

        def at(x):  # gathered, float64 (a gather is a copy already)
            return x.ravel()[idx].astype(np.float64, copy=False)

        sxx = moment(sq32, ones32)
        syy = moment(ones32, sq32)
        sxy = moment(ramp32, ramp32)
        sx = moment(ramp32, ones32)
        sy = moment(ones32, ramp32)
        sm = at(s_m)
        fa, fb, fg = alpha.ravel(), beta.ravel(), gamma.ravel()  # views
        bx, by, b1 = at(alpha), at(beta), at(t_1)
        # adjugate of [[sxx, sxy, sx], [sxy, syy, sy], [sx, sy, sm]] (symmetric); it scales the
        # solution by the window's determinant (>= 0), as the reference's adjugate solve does.
        al, be, ga, det = adjugate_solve(sxx, sxy, sx, syy, sy, sm, bx, by, b1)
        _singular_windows(det, al, be, ga)
        # Orientation: the reference flips by sign(n_z), then by sign(n . P) (sign 0 -> +1).
        # n . P = Z * (a*u + b*v + c) = Z * gamma at the window centre, so with Z > 0 the net
        # rule is "flip where gamma < 0"; a point at the origin (Z = 0) keeps sign(n_z).
        flip = ga < 0
        unfilled = np.flatnonzero(~centre_filled.ravel()[idx])  # few: holes in the filled depth
        if unfilled.size:
            rows, cols = np.divmod(idx[unfilled], u_c.shape[0])
            al_u, be_u, ga_u = al[unfilled], be[unfilled], ga[unfilled]
            c_p = ga_u - fx * al_u * u_c[cols] - fy * be_u * v_r[rows]
            flip[unfilled] = c_p < 0
        for x in (al, be, ga):
            np.negative(x, out=x, where=flip)
        fa[idx] = al
        fb[idx] = be
        fg[idx] = ga
    return alpha, beta, gamma


def adjugate_solve(sxx, sxy, sx, syy, sy, s1, tx, ty, t1):
    """(alpha, beta, gamma) = adj(M) (tx, ty, t1) for the symmetric normal matrix
    M = [[sxx, sxy, sx], [sxy, syy, sy], [sx, sy, s1]] of a window, and det(M).

    The solution is scaled by det(M) (>= 0), as the reference's adjugate solve is. Plain
    arithmetic, so the same function serves numpy arrays here and, compiled, the scalars of
    edge.depth._kernels (where the moments are int64, so the cofactors are exact).
    """
    c00 = syy * s1 - sy * sy
    c01 = sx * sy - sxy * s1
    c02 = sxy * sy - syy * sx
    c11 = sxx * s1 - sx * sx
    c12 = sxy * sx - sxx * sy
    c22 = sxx * syy - sxy * sxy
    det = sxx * c00 + sxy * c01 + sx * c02
    return (c00 * tx + c01 * ty + c02 * t1, c01 * tx + c11 * ty + c12 * t1, c02 * tx + c12 * ty + c22 * t1, det)


def _singular_windows(det, al, be, ga) -> None:
    """No normal (0 -> NaN) where the window's samples are collinear: one sample, or a row,
    column or diagonal line of them next to a hole. The normal matrix is singular there (its
    integer determinant is exactly 0): in exact arithmetic the adjugate solve gives 0, i.e. the
    reference's "no normal"; in floating point it gives a rounding residue whose direction and
    whether it is exactly 0 depend on summation order (MATLAB, the port and any two
    implementations differ). Such a sliver carries no surface orientation, and its residue
    normals bias the gravity estimate (measured: 4e-4 rad on the bench scene, from one-pixel
    rows of ground at the horizon). The compiled path (edge.depth._kernels) applies the same
    rule, so both agree on these pixels."""
    sing = np.flatnonzero(det == 0)  # exact: integers < 2^53
    for x in (al, be, ga):
        x[sing] = 0.0


def pixel_rays(intrinsics: Intrinsics, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """(c - cx) / fx per column and (r - cy) / fy per row, computed in float64, as ``dtype``."""
    u = (np.arange(intrinsics.width, dtype=np.float64) - intrinsics.cx) / intrinsics.fx
    v = (np.arange(intrinsics.height, dtype=np.float64) - intrinsics.cy) / intrinsics.fy
    return u.astype(dtype, copy=False), v.astype(dtype, copy=False)


def camera_normals(alpha: np.ndarray, beta: np.ndarray, gamma: np.ndarray, fx: float, fy: float,
                   u_c: np.ndarray, v_r: np.ndarray):
    """Window-local fit -> camera-frame normal (a, b, c) of the plane aX + bY + cZ = 1, not
    normalised, in the fit's dtype: a = fx*alpha, b = fy*beta, c = gamma - a*u_c - b*v_r.
    alpha and beta are overwritten with a and b."""
    t = alpha.dtype.type
    a = np.multiply(alpha, t(fx), out=alpha)
    b = np.multiply(beta, t(fy), out=beta)
    c = gamma - a * u_c[None, :]
    c -= b * v_r[:, None]
    return a, b, c


def unit_normals(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The normals (a, b, c) that exist (not 0, 0, 0), normalised: 3 x K float64."""
    norm2 = a * a
    norm2 += b * b
    norm2 += c * c
    keep = norm2 > 0  # windows without samples have no normal
    inv_norm = 1.0 / np.sqrt(norm2[keep].astype(np.float64, copy=False))
    return np.stack([a[keep] * inv_norm, b[keep] * inv_norm, c[keep] * inv_norm])


def clamped_arccos(cos: np.ndarray) -> np.ndarray:
    """arccos of cos clamped to [-1, 1], in place (float32 or float64). MATLAB's max(-1, NaN)
    is -1: a pixel without a normal (0/0 = NaN) gets pi, i.e. 180 degrees (fmax does the same)."""
    np.fmax(cos, -1.0, out=cos)
    np.fmin(cos, 1.0, out=cos)
    return np.arccos(cos, out=cos)


@dataclass(frozen=True)
class FitInput:
    """What every window radius of one frame shares: 1/Z, the masks and the pixel rays."""

    inv: np.ndarray  # 1/z where valid, 0 elsewhere (float64)
    valid: np.ndarray  # bool, C-contiguous
    filled: np.ndarray  # bool: the orienting point has z > 0
    u_c: np.ndarray  # (c - cx) / fx per column
    v_r: np.ndarray  # (r - cy) / fy per row
    fx: float
    fy: float


def fit_input(z: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics,
              z_points: np.ndarray | None = None) -> FitInput:
    valid = np.ascontiguousarray(valid, bool)
    inv = cv2.divide(1.0, np.ascontiguousarray(z, np.float64))  # IEEE 1/z, as np.divide
    inv = cv2.bitwise_and(inv, inv, mask=valid.view(np.uint8))  # 0 where not valid
    u_c, v_r = pixel_rays(intrinsics)
    zp = z if z_points is None else z_points
    return FitInput(inv, valid, zp > 0, u_c, v_r, float(intrinsics.fx), float(intrinsics.fy))


def plane_normals_from(fi: FitInput, radius: int):
    """(a, b, c) of :func:`plane_normals_raw` from a prepared :class:`FitInput`."""
    alpha, beta, gamma = local_plane_fit(fi.inv, fi.valid, radius, fi.filled, fi.u_c, fi.v_r, fi.fx, fi.fy)
    return camera_normals(alpha, beta, gamma, fi.fx, fi.fy, fi.u_c, fi.v_r)


def plane_normals_raw(z: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics, radius: int,
                      z_points: np.ndarray | None = None):
    """Normals (a, b, c) as three planar float64 HxW arrays, oriented but not normalised.

    z: camera depth (any unit, float64), used where ``valid``; valid: bool HxW;
    z_points: the depth used to orient the normal (defaults to ``z``; the reference keeps
    the unmasked, filled depth here). Normals point away from the camera (n . P >= 0).
    A window without any valid sample gives (0, 0, 0), i.e. NaN once normalised.
    """
    return plane_normals_from(fit_input(z, valid, intrinsics, z_points), radius)


def plane_normals(z: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics, radius: int,
                  z_points: np.ndarray | None = None) -> np.ndarray:
    """Unit normals (H, W, 3) float64; NaN where the window has no valid sample."""
    a, b, c = plane_normals_raw(z, valid, intrinsics, radius, z_points)
    norm = np.sqrt(a * a + b * b + c * c)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([a / norm, b / norm, c / norm], axis=-1)
