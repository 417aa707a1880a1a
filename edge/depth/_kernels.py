"""Compiled (numba) kernels of the exact ``gupta`` HHA path: float64, one thread.

Imported only on first use (edge.depth.hha_numba imports it inside a function), never by
``import edge`` or ``arborseg run --help``: importing numba costs time and the companion
computer may not have it; the numpy/cv2 code in normals.py, gravity.py and hha_float64.py
stays the fallback and the test oracle.

What is computed is exactly what the numpy path computes (see normals.py for the
window-local plane fit, gravity.py for the 45/15 degree scheme, hha_float64.py for the encoding);
only the summation order differs, by ~1e-15 relative. The reference tolerates far more: a
1e-11 relative change of the fitted planes or a 1e-9 change of g changes no pixel of either
reference frame (measured), so the uint8 output is the numpy path's.

- Plane-fit sums: one vertical pass (running sums over a column's 2R+1 rows, vectorised
  across columns) feeds both the box sum and the ramp sums; the horizontal pass is a running
  sum along the row. The validity-mask moments (count, sum dx, dx^2, dy, dx dy, dy^2) run in
  int64, so they are exact; a column or window whose count drops to 0 has its float sums
  reset to exactly 0, so an empty window gives the NaN normal as the reference's zero sums do
  (no float residue of an emptied running sum can fake a normal).
- The 3x3 solve of a partly empty window is normals.adjugate_solve itself, compiled here on
  int64 moments. numba's on-disk cache (cache=True) tracks only this file: after editing that
  function, delete edge/depth/__pycache__/*.nbi / *.nbc so the kernels are compiled again.
- Collinear samples (a singular normal matrix: integer determinant 0) give no normal, as
  normals._singular_windows does.
- Gravity: one fused pass over the compacted unit normals (dot with g -> floor/wall class ->
  the six weighted outer-product sums, no 6 x K temporaries) fixes the normals far from the
  thresholds and flags the rest; the iterations re-classify only those (edge.depth.gravity.iterate
  drives them through hha_numba.CompiledBands). Only that reduction may be reassociated (fastmath "reassoc")
  so it vectorises; the eigen-solve of the 3x3 matrix stays in numpy.
- Angle and encoding: the 7x7 fit writes the clamped cosines row by row; numpy's (SIMD)
  arccos follows; one pass writes the three uint8 channels with MATLAB rounding (half away
  from zero, saturate, NaN -> 0) as :func:`edge.depth.hha_float64.round_half_away_u8`.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .normals import adjugate_solve

_OPTS = dict(cache=True, nogil=True, error_model="numpy")
_adjugate_solve = njit(**_OPTS)(adjugate_solve)


@njit(**_OPTS)
def prepare(depth_m, missing, use_missing, inv, valid, filled):
    """filled = depth finite and > 0; valid = filled and not missing; inv = 1/z_cm where valid
    (z_cm = 100 * depth), else 0. Returns (number valid, number filled)."""
    h, w = depth_m.shape
    n_valid = 0
    n_filled = 0
    for r in range(h):
        for c in range(w):
            d = depth_m[r, c]
            ok = d > 0.0 and d < np.inf  # NaN compares false
            filled[r, c] = ok
            v = ok and not (use_missing and missing[r, c])
            valid[r, c] = v
            inv[r, c] = 1.0 / (d * 100.0) if v else 0.0
            n_valid += v
            n_filled += ok
    return n_valid, n_filled


@njit(**_OPTS)
def _vertical_step(inv, valid, r, radius, v0, v1, m0, m1, m2):
    """Advance the column sums from the window centred on row r - 1 to the one on row r.

    v0 = sum inv, v1 = sum dy * inv over rows r - R .. r + R (zero outside the image);
    m0, m1, m2 = sum m, dy * m, dy^2 * m of the validity mask, in int64 (exact).
    """
    h, w = inv.shape
    r_in = r + radius
    r_out = r - radius - 1
    k_in = radius + 1
    k_in2 = k_in * k_in
    k_out2 = radius * radius
    has_in = 0 <= r_in < h
    has_out = 0 <= r_out < h
    for c in range(w):
        x_in = inv[r_in, c] if has_in else 0.0
        x_out = inv[r_out, c] if has_out else 0.0
        b_in = np.int64(valid[r_in, c]) if has_in else np.int64(0)
        b_out = np.int64(valid[r_out, c]) if has_out else np.int64(0)
        # window rows shift by one: every dy drops by 1 (hence "- new sum")
        n0 = m0[c] - b_out + b_in
        p = m1[c] + radius * b_out + k_in * b_in
        m2[c] = m2[c] - k_out2 * b_out + k_in2 * b_in - 2 * p + n0
        m1[c] = p - n0
        m0[c] = n0
        if n0 == 0:
            v0[c] = 0.0
            v1[c] = 0.0
        else:
            s0 = v0[c] + (x_in - x_out)
            v1[c] = v1[c] + ((radius * x_out + k_in * x_in) - s0)
            v0[c] = s0


@njit(**_OPTS)
def _fit_row(r, radius, v0, v1, m0, m1, m2, filled, u_c, v_r, fx, fy, gamma_scale, a_row, b_row, c_row):
    """Horizontal running sums of one row, then the local plane fit of every pixel of it.

    v0 .. m2 hold column c at index c + 2R + 1, with 2R + 1 zeros of padding on both sides. Writes the camera-frame normal
    (a, b, c), oriented away from the camera and scaled by the window's (positive)
    determinant as in normals.local_plane_fit; (0, 0, 0) for an empty window.
    """
    w = a_row.shape[0]
    k = 2 * radius + 1
    full = k * k
    k_in = radius + 1
    k_in2 = k_in * k_in
    k_out2 = radius * radius
    v_rr = v_r[r]
    t0 = 0.0  # sum v0
    ta = 0.0  # sum dx * v0
    tb = 0.0  # sum v1
    s0 = np.int64(0)
    sx = np.int64(0)
    sxx = np.int64(0)
    sy = np.int64(0)
    sxy = np.int64(0)
    syy = np.int64(0)
    # The window of column c covers padded indices c + R + 1 .. c + 3R + 1. Start from the
    # window of column -R - 1 (all left padding, sums 0) and step R times to reach column 0.
    for c in range(-radius, w):
        j_in = c + 3 * radius + 1  # entering: dx = +R
        j_out = c + radius  # leaving: dx = -R - 1 before the step
        b_in = m0[j_in]
        b_out = m0[j_out]
        n0 = s0 - b_out + b_in
        p = sx + radius * b_out + k_in * b_in
        sxx = sxx - k_out2 * b_out + k_in2 * b_in - 2 * p + n0
        sx = p - n0
        s0 = n0
        y_in = m1[j_in]
        y_out = m1[j_out]
        q = sxy + radius * y_out + k_in * y_in
        sy = sy - y_out + y_in
        sxy = q - sy
        syy = syy - m2[j_out] + m2[j_in]
        if n0 == 0:
            t0 = 0.0
            ta = 0.0
            tb = 0.0
        else:
            x_in = v0[j_in]
            x_out = v0[j_out]
            t0n = t0 + (x_in - x_out)
            ta = ta + ((radius * x_out + k_in * x_in) - t0n)
            t0 = t0n
            tb = tb + (v1[j_in] - v1[j_out])
        if c < 0:
            continue
        if n0 == full:
            al = ta
            be = tb
            ga = t0 * gamma_scale
        elif n0 == 0:
            al = 0.0
            be = 0.0
            ga = 0.0
        else:
            # int64 moments: the cofactors and the determinant are exact
            al, be, ga, det = _adjugate_solve(sxx, sxy, sx, syy, sy, n0, ta, tb, t0)
            if det == 0:
                # collinear samples: no normal (normals._singular_windows)
                al = 0.0
                be = 0.0
                ga = 0.0
            # n . P = Z * gamma at the centre: flip where gamma < 0; a centre without depth
            # (the origin) keeps the reference's sign(n_z) rule.
            if filled[r, c]:
                flip = ga < 0.0
            else:
                flip = (ga - fx * al * u_c[c] - fy * be * v_rr) < 0.0
            if flip:
                al = -al
                be = -be
                ga = -ga
        a = al * fx
        b = be * fy
        a_row[c] = a
        b_row[c] = b
        c_row[c] = (ga - a * u_c[c]) - b * v_rr


@njit(**_OPTS)
def _fit_state(w, radius):
    pad = 2 * radius + 1
    n = w + 2 * pad
    return (np.zeros(n), np.zeros(n), np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n, np.int64), pad)


@njit(**_OPTS)
def _fit_rows(inv, valid, filled, u_c, v_r, fx, fy, radius, gamma_scale, g, cos_out, nx, ny, nz, cosines):
    """The (2R+1)^2 plane fit of every pixel, row by row; per row either the clamped cosines
    with g into cos_out (``cosines``) or the unit normals of the non-empty windows appended
    to nx, ny, nz. Returns the number of normals appended."""
    h, w = inv.shape
    v0, v1, m0, m1, m2, pad = _fit_state(w, radius)
    a_row = np.empty(w)
    b_row = np.empty(w)
    c_row = np.empty(w)
    k = 0
    for r in range(-radius, h):  # from the all-zero window of row -R - 1
        _vertical_step(inv, valid, r, radius, v0[pad:pad + w], v1[pad:pad + w], m0[pad:pad + w],
                       m1[pad:pad + w], m2[pad:pad + w])
        if r < 0:
            continue
        _fit_row(r, radius, v0, v1, m0, m1, m2, filled, u_c, v_r, fx, fy, gamma_scale, a_row, b_row, c_row)
        if cosines:
            _row_cosines(a_row, b_row, c_row, g, cos_out[r])
        else:
            k = _row_unit_normals(a_row, b_row, c_row, nx, ny, nz, k)
    return k


@njit(**_OPTS)
def _row_unit_normals(a_row, b_row, c_row, nx, ny, nz, k):
    for c in range(a_row.shape[0]):
        a = a_row[c]
        b = b_row[c]
        cc = c_row[c]
        norm2 = (a * a + b * b) + cc * cc
        if norm2 > 0.0:
            inv_norm = 1.0 / math.sqrt(norm2)
            nx[k] = a * inv_norm
            ny[k] = b * inv_norm
            nz[k] = cc * inv_norm
            k += 1
    return k


@njit(**_OPTS)
def _row_cosines(a_row, b_row, c_row, g, cos_row):
    g0, g1, g2 = g[0], g[1], g[2]
    for c in range(a_row.shape[0]):
        a = a_row[c]
        b = b_row[c]
        cc = c_row[c]
        cos = (a * g0 + b * g1) + cc * g2
        norm = math.sqrt((a * a + b * b) + cc * cc)
        cos = cos / norm  # 0/0 = NaN for an empty window
        if not (cos >= -1.0):  # MATLAB max(-1, NaN) = -1 -> 180 degrees
            cos = -1.0
        elif cos > 1.0:
            cos = 1.0
        cos_row[c] = cos


@njit(**_OPTS)
def gravity_normals(inv, valid, filled, u_c, v_r, fx, fy, radius, gamma_scale, nx, ny, nz):
    """Unit normals of every non-empty (2R+1)^2 window, compacted into nx, ny, nz (length >= H*W).
    Returns their count K."""
    return _fit_rows(inv, valid, filled, u_c, v_r, fx, fy, radius, gamma_scale, np.zeros(3), np.empty((1, 1)),
                     nx, ny, nz, False)


@njit(inline="always")
def _normal_and_abs_cos(nx, ny, nz, i, g0, g1, g2):
    """Normal i and |n . g|."""
    x = nx[i]
    y = ny[i]
    z = nz[i]
    return x, y, z, abs(x * g0 + y * g1 + z * g2)


@njit(inline="always")
def _add_outer(sums, wt, x, y, z):
    """sums + wt * (xx, xy, xz, yy, yz, zz): the six distinct entries of wt n n^T."""
    sxx, sxy, sxz, syy, syz, szz = sums
    wx = wt * x
    wy = wt * y
    return (sxx + wx * x, sxy + wx * y, sxz + wx * z, syy + wy * y, syz + wy * z, szz + (wt * z) * z)


@njit(inline="always")
def _store6(sums, out):
    for j in range(6):
        out[j] = sums[j]


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc"})
def gravity_split(nx, ny, nz, k, g, cos_t, sin_t, band, fixed, near_flag):
    """Full pass for the iterations near direction g: fixed[:6] = the (xx, xy, xz, yy, yz, zz)
    sums, walls minus floors, over the normals whose class cannot change while the estimate
    stays within ``band`` of g (| |g . n| - threshold | > band). The others (candidates) get
    near_flag 1, for :func:`gravity_candidates`; returns their number."""
    sums = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    g0, g1, g2 = g[0], g[1], g[2]
    m = 0
    for i in range(k):
        x, y, z, s = _normal_and_abs_cos(nx, ny, nz, i, g0, g1, g2)
        near = abs(s - cos_t) <= band or abs(s - sin_t) <= band
        wt = 0.0 if near else (1.0 if s < sin_t else 0.0) - (1.0 if s > cos_t else 0.0)
        m += near
        near_flag[i] = near
        sums = _add_outer(sums, wt, x, y, z)
    _store6(sums, fixed)
    return m


@njit(**_OPTS)
def gravity_candidates(nx, ny, nz, k, near_flag, cx, cy, cz):
    """The normals :func:`gravity_split` flagged, compacted into cx, cy, cz; returns their number."""
    m = 0
    for i in range(k):
        if near_flag[i]:
            cx[m] = nx[i]
            cy[m] = ny[i]
            cz[m] = nz[i]
            m += 1
    return m


@njit(**_OPTS)
def gravity_candidate_pass(cx, cy, cz, m, g, cos_t, sin_t, cls, acc):
    """Classify the m candidates against g (+1 wall, -1 floor, 0 neither) into cls and sum
    their weighted outer products into acc[:6]. Returns how many changed class."""
    sums = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    g0, g1, g2 = g[0], g[1], g[2]
    changed = 0
    for i in range(m):
        x, y, z, s = _normal_and_abs_cos(cx, cy, cz, i, g0, g1, g2)
        c = np.int8(1) if s < sin_t else (np.int8(-1) if s > cos_t else np.int8(0))
        changed += c != cls[i]
        cls[i] = c
        sums = _add_outer(sums, float(c), x, y, z)
    _store6(sums, acc)
    return changed


@njit(**_OPTS)
def _u8(x):
    """MATLAB uint8(): round half away from zero, saturate, NaN -> 0."""
    y = np.floor(x)
    if x - y >= 0.5:
        y += 1.0
    if not (y >= 0.0):  # negative or NaN
        return np.uint8(0)
    if y >= 255.0:
        return np.uint8(255)
    return np.uint8(y)


@njit(**_OPTS)
def angle_cosines(inv, valid, filled, u_c, v_r, fx, fy, radius, gamma_scale, g, cos_out):
    """cos_out = cosine of the angle between the (2R+1)^2 plane-fit normal and g, clamped to
    [-1, 1]; -1 (180 degrees) where the window is empty. numpy's arccos follows (SIMD,
    several times faster than a scalar acos here, and the numpy path's own function)."""
    none = np.empty(0)
    _fit_rows(inv, valid, filled, u_c, v_r, fx, fy, radius, gamma_scale, g, cos_out, none, none, none, True)


@njit(**_OPTS)
def _z_cm(d):
    """Camera depth in cm, 0 where the depth is invalid (as hha_float64._normals_input)."""
    return d * 100.0 if (d > 0.0 and d < np.inf) else 0.0


@njit(**_OPTS)
def encode_channels(depth_m, angle_rad, u_c, v_r, r01, r11, r21, camera_height_cm, use_camera_height,
                    floor_if_above, floor_fallback, out):
    """out[..., 0] = uint8(31000 / max(Z, 100)), out[..., 1] = uint8(height in cm),
    out[..., 2] = uint8(degrees(angle) + 38); Z = depth in cm, 0 where invalid.

    height = -Z (R01 u + R11 v + R21) (camera frame rotated to gravity), plus the camera
    height when given, else minus the lowest point (or the virtual floor when the lowest
    point is above ``floor_if_above``). Returns the floor used (NaN with a camera height).
    """
    h, w = depth_m.shape
    to_deg = 180.0 / math.pi  # np.degrees multiplies by this constant
    floor = 0.0
    if not use_camera_height:
        floor = np.inf
        for r in range(h):
            row_f = r11 * v_r[r] + r21
            for c in range(w):
                hh = -(_z_cm(depth_m[r, c]) * (r01 * u_c[c] + row_f))
                floor = min(floor, hh)
        if floor > floor_if_above:
            floor = floor_fallback
    for r in range(h):
        row_f = r11 * v_r[r] + r21
        for c in range(w):
            z = _z_cm(depth_m[r, c])
            hh = -(z * (r01 * u_c[c] + row_f))
            out[r, c, 0] = _u8(31000.0 / max(z, 100.0))
            out[r, c, 1] = _u8(hh + camera_height_cm if use_camera_height else hh - floor)
            out[r, c, 2] = _u8(angle_rad[r, c] * to_deg + 38.0)
    return np.nan if use_camera_height else floor
