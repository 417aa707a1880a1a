"""The reference's gravity scheme written plainly: every normal classified in every iteration."""
from __future__ import annotations

import math

import numpy as np

from ..gravity import next_direction
from ..shared import DOWN, ITERATIONS, STAGES_DEG


def gravity_from_normals_reference(normals: np.ndarray, start=DOWN) -> np.ndarray:
    """Gravity from 3 x K unit normals (no NaN): two stages of five iterations, 45 then 15
    degree thresholds, each iteration's g the smallest eigenvector of walls minus floors."""
    normals = np.asarray(normals, np.float64).T
    g = np.asarray(start, np.float64)
    for t in STAGES_DEG:
        cos_t, sin_t = math.cos(math.radians(t)), math.sin(math.radians(t))
        for _ in range(ITERATIONS):
            s = normals @ g
            floor = np.abs(s) > cos_t
            wall = np.abs(s) < sin_t
            nw, nf = normals[wall], normals[floor]
            g = next_direction(g, nw.T @ nw - nf.T @ nf)
    return g
