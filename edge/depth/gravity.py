"""Gravity direction from surface normals (the reference's getYDir) and the rotation to it.

The reference starts from camera "down" (0, 1, 0) and runs two stages of five
iterations, with thresholds of 45 then 15 degrees. In each iteration the normals nearly
parallel to g (floor/ceiling) and nearly perpendicular to it (walls; tree trunks act as
walls) give A = sum_walls n n^T - sum_floors n n^T, and the new g is the eigenvector of
A with the smallest eigenvalue.

:func:`iterate` runs that scheme once for every backend and gives the same g (to
rounding): a normal can only change class between iterations if its |g . n| lies within
|g - g_ref| of a threshold, where g_ref is the direction its class was last computed for.
So a full pass classifies every normal once, sums the normals that cannot change class
into a fixed part of A, and keeps the few near the thresholds as candidates that are
re-classified every iteration. It re-classifies everything only when g moves further than
the band. An iteration whose classes do not change reproduces the previous g exactly, so
the stage ends there. A backend supplies the two passes (:class:`BandClassifier`): numpy
here, compiled kernels in edge.depth.hha_numba.
"""
from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from .shared import DOWN, GRAVITY_BAND, ITERATIONS, STAGES_DEG

#: float32 classification error (~1e-7) is kept far inside this widening of the candidate band
FLOAT32_MARGIN = 1e-5


class GravityEstimateError(ValueError):
    """Too few usable normals to estimate gravity."""


class GravityUnsupported(GravityEstimateError):
    """The normals do not determine gravity (one plane only: the ground seen from above, a wall)."""


def require_count(count: int, min_normals: int, what: str = "normals", approximate: bool = False) -> None:
    """Raise GravityEstimateError when fewer than ``min_normals`` pixels or normals are there."""
    if count < min_normals:
        about = "about " if approximate else ""
        raise GravityEstimateError(f"gravity: only {about}{count} {what} (need {min_normals})")


def next_direction(g: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The eigenvector of A with the smallest eigenvalue, on the side of g."""
    _, vecs = np.linalg.eigh(a)
    g_new = vecs[:, 0]
    s = float(g @ g_new)
    return g_new * (1.0 if s >= 0 else -1.0)


class BandClassifier(Protocol):
    def classify_all(self, g_ref: np.ndarray, cos_t: float, sin_t: float, band: float) -> None:
        """Fix the class of every normal farther than ``band`` from both thresholds (for g_ref);
        keep the others as candidates."""

    def reclassify(self, g: np.ndarray, cos_t: float, sin_t: float) -> bool:
        """Classify the candidates for g; whether any class differs from the last call's."""

    def matrix(self) -> np.ndarray:
        """A (3x3) of the fixed normals and the candidates as last classified."""


def iterate(classifier: BandClassifier, start=DOWN, band: float = GRAVITY_BAND) -> np.ndarray:
    """The reference's 45-then-15 degree scheme over the normals ``classifier`` holds (module doc)."""
    g = np.array(start, np.float64)
    for t in STAGES_DEG:
        cos_t, sin_t = math.cos(math.radians(t)), math.sin(math.radians(t))
        g_ref = None
        for _ in range(ITERATIONS):
            fresh = g_ref is None or float(np.linalg.norm(g - g_ref)) > band
            if fresh:
                g_ref = g.copy()
                classifier.classify_all(g_ref, cos_t, sin_t, band)
            changed = classifier.reclassify(g, cos_t, sin_t)
            if not changed and not fresh:
                break  # same classes -> same A -> same g for the rest of this stage
            g = next_direction(g, classifier.matrix())
    return g


def _matrix(p: np.ndarray, wt: np.ndarray) -> np.ndarray:
    """sum_i wt_i n_i n_i^T from the six product rows p (6 x K)."""
    xx, xy, xz, yy, yz, zz = p @ wt
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])


class _NumpyBands:
    """The two passes on numpy: the full pass classifies in float32 (only normals farther than
    ``band`` + FLOAT32_MARGIN from both thresholds get a fixed class there, so float32's 1e-7
    cannot change one) and sums them as (6 x K products) @ (class weights)."""

    def __init__(self, n: np.ndarray) -> None:
        self.n = n
        self.n32 = n.astype(np.float32)
        x, y, z = n
        self.products = np.stack([x * x, x * y, x * z, y * y, y * z, z * z])  # the six entries of n n^T

    def classify_all(self, g_ref, cos_t, sin_t, band):
        abs_s = np.abs(g_ref.astype(np.float32) @ self.n32)
        m = band + FLOAT32_MARGIN
        wall = abs_s < np.float32(sin_t - m)
        floor = abs_s > np.float32(cos_t + m)
        near = np.abs(abs_s - np.float32(cos_t)) <= np.float32(m)
        near |= np.abs(abs_s - np.float32(sin_t)) <= np.float32(m)
        fixed_wt = wall.astype(np.float64)
        fixed_wt -= floor
        self.a_fixed = _matrix(self.products, fixed_wt)
        self.cand = self.n[:, near]
        self.cls = None

    def reclassify(self, g, cos_t, sin_t):
        abs_s = np.abs(g @ self.cand)
        cls = (abs_s < sin_t).astype(np.float64) - (abs_s > cos_t)  # +1 wall, -1 floor, 0 neither
        changed = self.cls is None or not np.array_equal(cls, self.cls)
        self.cls = cls
        return changed

    def matrix(self):
        return self.a_fixed + (self.cand * self.cls) @ self.cand.T


def gravity_from_normals(normals: np.ndarray, start=DOWN, band: float = GRAVITY_BAND) -> np.ndarray:
    """Gravity (unit, camera frame, pointing down) from unit normals, 3 x K planar (no NaN)."""
    n = np.ascontiguousarray(normals, np.float64)
    if n.ndim != 2 or n.shape[0] != 3:
        raise ValueError(f"normals: expected a 3 x K array, got shape {n.shape}")
    return iterate(_NumpyBands(n), start, band)


def estimate_from_normals(normals: np.ndarray, min_normals: int, *, represented: int | None = None,
                          classifier: BandClassifier | None = None) -> np.ndarray:
    """Gravity from unit normals (3 x K): raises GravityEstimateError when there are fewer than
    ``min_normals`` (each standing for ``represented`` pixels when given: a subsampled grid),
    and GravityUnsupported when they do not determine g. classifier: the band passes to run
    the scheme on (numpy's on ``normals`` by default)."""
    require_count(normals.shape[1] * (represented or 1), min_normals, approximate=represented is not None)
    g = gravity_from_normals(normals) if classifier is None else iterate(classifier)
    check_support(normals, g)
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
