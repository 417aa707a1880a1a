"""Gravity direction from surface normals (the reference's getYDir) and the rotation to it.

The reference starts from camera "down" (0, 1, 0) and runs two stages of five
iterations, with thresholds of 45 then 15 degrees. In each iteration the normals nearly
parallel to g (floor/ceiling) and nearly perpendicular to it (walls; tree trunks act as
walls) give A = sum_walls n n^T - sum_floors n n^T, and the new g is the eigenvector of
A with the smallest eigenvalue.

The fast version gives the same g (to rounding): a normal can only change class between
iterations if its |g . n| lies within |g - g_ref| of a threshold, where g_ref is the
direction its class was last computed for. So each pass classifies every normal once,
sums the normals that cannot change class into a fixed part of A, and keeps the few
near the thresholds as candidates that are re-classified every iteration. It
re-classifies everything only when g moves further than the band. An iteration whose
classes do not change reproduces the previous g exactly, so the stage ends there.
"""
from __future__ import annotations

import math

import numpy as np

STAGES_DEG = (45.0, 15.0)
ITERATIONS = 5
DOWN = np.array([0.0, 1.0, 0.0])
#: float32 classification error (~1e-7) is kept far inside this widening of the candidate band
FLOAT32_MARGIN = 1e-5


class GravityEstimateError(ValueError):
    """Too few usable normals to estimate gravity."""


def _eig_smallest(a: np.ndarray) -> np.ndarray:
    _, vecs = np.linalg.eigh(a)
    return vecs[:, 0]


def _update(g: np.ndarray, a: np.ndarray) -> np.ndarray:
    g_new = _eig_smallest(a)
    s = float(g @ g_new)
    return g_new * (1.0 if s >= 0 else -1.0)


def gravity_from_normals_reference(normals: np.ndarray, start=DOWN) -> np.ndarray:
    """The reference scheme written plainly (3 x K unit normals, no NaN). Test oracle and baseline."""
    normals = np.asarray(normals, np.float64).T
    g = np.asarray(start, np.float64)
    for t in STAGES_DEG:
        cos_t, sin_t = math.cos(math.radians(t)), math.sin(math.radians(t))
        for _ in range(ITERATIONS):
            s = normals @ g
            floor = np.abs(s) > cos_t
            wall = np.abs(s) < sin_t
            nw, nf = normals[wall], normals[floor]
            g = _update(g, nw.T @ nw - nf.T @ nf)
    return g


def _classes(abs_s: np.ndarray, cos_t: float, sin_t: float) -> np.ndarray:
    """+1 wall, -1 floor, 0 neither (the weight of n n^T in A)."""
    return (abs_s < sin_t).astype(np.float64) - (abs_s > cos_t)


def _weighted_outer(n: np.ndarray, wt: np.ndarray) -> np.ndarray:
    """sum_i wt_i n_i n_i^T for planar normals n (3 x K)."""
    return (n * wt) @ n.T


def _outer_products(n: np.ndarray) -> np.ndarray:
    """The six distinct entries of n n^T per normal (6 x K): xx, xy, xz, yy, yz, zz."""
    x, y, z = n
    return np.stack([x * x, x * y, x * z, y * y, y * z, z * z])


def _matrix(p: np.ndarray, wt: np.ndarray) -> np.ndarray:
    """sum_i wt_i n_i n_i^T from the six product rows p (6 x K)."""
    xx, xy, xz, yy, yz, zz = p @ wt
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])


def gravity_from_normals(normals: np.ndarray, start=DOWN, band: float = 0.03) -> np.ndarray:
    """Gravity (unit, camera frame, pointing down) from unit normals, 3 x K planar (no NaN).

    A full pass classifies every normal once, in float32 (only normals farther than
    ``band`` + FLOAT32_MARGIN from both thresholds get a fixed class there, so float32's
    1e-7 cannot change one),
    and sums them as (6 x K products) @ (class weights), one matrix-vector product.
    """
    n = np.ascontiguousarray(normals, np.float64)
    if n.ndim != 2 or n.shape[0] != 3:
        raise ValueError(f"normals: expected a 3 x K array, got shape {n.shape}")
    n32 = n.astype(np.float32)
    products = _outer_products(n)
    g = np.asarray(start, np.float64).copy()
    for t in STAGES_DEG:
        cos_t, sin_t = math.cos(math.radians(t)), math.sin(math.radians(t))
        g_ref = None
        prev_cls = None
        for _ in range(ITERATIONS):
            if g_ref is None or np.linalg.norm(g - g_ref) > band:
                # Full pass: classify every normal against the current g.
                g_ref = g.copy()
                abs_s = np.abs(g_ref.astype(np.float32) @ n32)
                m = band + FLOAT32_MARGIN
                wall = abs_s < np.float32(sin_t - m)
                floor = abs_s > np.float32(cos_t + m)
                near = np.abs(abs_s - np.float32(cos_t)) <= np.float32(m)
                near |= np.abs(abs_s - np.float32(sin_t)) <= np.float32(m)
                fixed_wt = wall.astype(np.float64)
                fixed_wt -= floor
                a_fixed = _matrix(products, fixed_wt)
                cand = n[:, near]
                prev_cls = None
            cls = _classes(np.abs(g @ cand), cos_t, sin_t)
            if prev_cls is not None and np.array_equal(cls, prev_cls):
                break  # same classes -> same A -> same g for the rest of this stage
            prev_cls = cls
            g = _update(g, a_fixed + _weighted_outer(cand, cls))
    return g


def rotation_to_gravity(g: np.ndarray) -> np.ndarray:
    """R_g taking y0 = (0, 1, 0) onto g (Rodrigues); identity when they are within 0.1 degree."""
    g = np.asarray(g, np.float64)
    phi = math.acos(max(-1.0, min(1.0, float(DOWN @ g))))
    if math.degrees(phi) <= 0.1:
        return np.eye(3)
    axis = np.cross(DOWN, g)
    axis /= np.linalg.norm(axis)
    s = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(phi) * s + (1.0 - math.cos(phi)) * (s @ s)


#: an estimate is supported when at least this share of the normals are floor-like (within 15
#: degrees of g) ...
MIN_FLOOR_SHARE = 0.02
#: ... or the wall-like normals (within 15 degrees of perpendicular to g) span two directions:
#: the second-largest eigenvalue of their scatter at least this share of the largest
MIN_WALL_SPREAD = 0.02


class GravityUnsupported(GravityEstimateError):
    """The normals do not determine gravity (one plane only: the ground seen from above, a wall)."""


def gravity_support(normals: np.ndarray, g: np.ndarray) -> tuple[float, float]:
    """(floor share, wall spread) of unit normals (3 x K) for the estimate g; see MIN_FLOOR_SHARE
    and MIN_WALL_SPREAD. A single plane gives (0, ~0) whatever g the scheme settled on."""
    n = np.asarray(normals, np.float64)
    if n.shape[1] == 0:
        return 0.0, 0.0
    s = np.abs(np.asarray(g, np.float64) @ n)
    floor = float(np.count_nonzero(s > math.cos(math.radians(STAGES_DEG[-1])))) / n.shape[1]
    walls = n[:, s < math.sin(math.radians(STAGES_DEG[-1]))]
    if walls.shape[1] < 2:
        return floor, 0.0
    ev = np.linalg.eigvalsh(walls @ walls.T)  # ascending
    return floor, float(ev[1] / ev[2]) if ev[2] > 0 else 0.0


def check_support(normals: np.ndarray, g: np.ndarray) -> None:
    """Raise GravityUnsupported when the normals cannot have determined g."""
    floor, spread = gravity_support(normals, g)
    if floor < MIN_FLOOR_SHARE and spread < MIN_WALL_SPREAD:
        raise GravityUnsupported(f"gravity: the scene does not determine 'up' ({100 * floor:.1f} % floor-like "
                                 f"normals, wall spread {spread:.3f}: one plane, such as the ground seen from "
                                 "above or a wall seen face-on)")
