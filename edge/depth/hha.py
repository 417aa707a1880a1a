"""HHA and HA encodings of metric depth (Gupta et al., ECCV 2014; Digumarti et al., ICRA 2019).

Encodings (HxWx3 uint8, HxWx2 for ``ha``; R = disparity/depth, G = height, B = angle, as in
the reference PNGs):
- ``gupta``: the reference's fixed constants (disparity 31000 / max(Z_cm, 100), height in cm
  above the lowest point, angle + 38), bit-compatible with the MATLAB code;
- ``normalized``: the tree paper's; each channel's training range (:class:`HhaRanges`) maps
  linearly to [1, 255], 0 marks invalid depth, depth inverted (nearest = 255);
- ``ha``: the normalized depth and angle channels only, for when height is unknown.

This module checks the inputs and picks the path that computes them; each path is a module
with the same ``encode`` function:
- :mod:`edge.depth.hha_numba`: ``gupta`` on compiled numba kernels (when numba is installed);
- :mod:`edge.depth.hha_float64`: the exact numpy/cv2 path (``gupta`` without numba, and
  ``normalized`` / ``ha`` with ``exact=True``); the same uint8 as the compiled kernels;
- :mod:`edge.depth.hha_float32`: ``normalized`` and ``ha`` by default, several times faster
  and within one uint8 level of the exact path.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..frame import Intrinsics
from . import hha_float32, hha_float64, hha_numba
from .gravity import GravityEstimateError
from .shared import (ENCODINGS, MIN_GRAVITY_NORMALS, HhaRanges, check_depth, check_gravity,
                     check_missing)


@dataclass
class HhaResult:
    image: np.ndarray
    gravity: np.ndarray | None
    gravity_estimated: bool = False
    all_invalid: bool = False
    notes: list[str] = field(default_factory=list)


def _path(encoding: str, exact: bool, compiled: bool):
    """The module that computes ``encoding``: see the module doc."""
    if encoding == "gupta":
        return hha_numba if compiled else hha_float64
    return hha_float64 if exact else hha_float32


def compute_hha(depth_m: np.ndarray, intrinsics: Intrinsics, *, encoding: str = "gupta", gravity=None,
                camera_height: float | None = None, ranges: HhaRanges | None = None,
                missing: np.ndarray | None = None,
                min_gravity_normals: int = MIN_GRAVITY_NORMALS, exact: bool = False,
                backend: str = "auto", workspace=None) -> HhaResult:
    """:func:`hha` with what a stage needs to know: the gravity used, whether it was estimated,
    whether the frame had no valid depth at all. Raises GravityEstimateError when gravity
    is not given and cannot be estimated.

    workspace: an :class:`edge.depth.hha_numba.Workspace` to reuse scratch buffers across
    calls (what a stage does); without one each call allocates its own."""
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding: expected one of {', '.join(ENCODINGS)}, got {encoding!r}")
    if backend not in hha_numba.BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(hha_numba.BACKENDS)}, got {backend!r}")
    # only gupta has compiled kernels: the other encodings never import numba (a second's import
    # that would otherwise land on a live stream's first frame)
    compiled = encoding == "gupta" and hha_numba.use_numba(backend)
    if ranges is not None and not isinstance(ranges, HhaRanges):
        ranges = HhaRanges.from_dict(ranges)
    d = check_depth(depth_m, intrinsics)
    g = check_gravity(gravity)
    mask = check_missing(missing, intrinsics.shape)
    image, g, estimated = _path(encoding, exact, compiled).encode(
        d, intrinsics, encoding, g, camera_height, ranges or HhaRanges(), mask, min_gravity_normals, workspace)
    if image is None:
        channels = 2 if encoding == "ha" else 3
        return HhaResult(np.zeros(intrinsics.shape + (channels,), np.uint8), g, all_invalid=True,
                         notes=["no valid depth"])
    return HhaResult(image, g, gravity_estimated=estimated)


def hha(depth_m: np.ndarray, intrinsics: Intrinsics, *, encoding: str = "gupta", gravity=None,
        camera_height: float | None = None, ranges: HhaRanges | None = None,
        missing: np.ndarray | None = None, exact: bool = False, backend: str = "auto",
        workspace=None) -> np.ndarray:
    """HHA (HxWx3 uint8; HxWx2 for ``ha``) of depth in metres (float32/float64, NaN invalid).

    gravity: unit vector in the camera frame pointing down (estimated when None);
    camera_height: metres above the ground (height = camera_height + height relative to
    the camera, instead of the reference's lowest-point rule); missing: bool mask of
    pixels whose depth was filled in (the reference's raw == 0), excluded from normals;
    exact: compute ``normalized`` / ``ha`` in float64 like ``gupta`` (slower; the default
    float32 path agrees to within the tolerances of tests/test_hha_fast.py);
    backend: for ``gupta``, "auto" (compiled numba kernels when numba is importable and the
    environment variable ARBORSEG_NO_NUMBA is unset), "numba" or "numpy" (the numpy/cv2
    code; same uint8 output); workspace: see :func:`compute_hha`.
    """
    return compute_hha(depth_m, intrinsics, encoding=encoding, gravity=gravity, camera_height=camera_height,
                       ranges=ranges, missing=missing, exact=exact, backend=backend,
                       workspace=workspace).image


def warm_up(encoding: str, ranges: HhaRanges | None = None, backend: str = "auto") -> float:
    """Run ``encoding`` once on a tiny slanted plane, with gravity estimated and given, so that
    every import, first-call cost and (for ``gupta``) kernel compile is paid now: call it in a
    stage's open(), not on a live stream's first frame. Returns the seconds taken."""
    t = time.perf_counter()
    if encoding == "gupta" and hha_numba.use_numba(backend):
        hha_numba.warm_up()
    w, h = 48, 40
    intr = Intrinsics(40.0, 40.0, (w - 1) / 2, (h - 1) / 2, w, h)
    depth = np.broadcast_to(2.0 + 0.01 * np.arange(h, dtype=np.float32)[:, None], (h, w)).copy()
    depth[:4, :6] = np.nan
    try:
        compute_hha(depth, intr, encoding=encoding, ranges=ranges, backend=backend, min_gravity_normals=10)
    except GravityEstimateError:
        pass  # a single plane may not determine "up"; the estimate's code has run
    compute_hha(depth, intr, encoding=encoding, gravity=np.array([0.0, 1.0, 0.0]), camera_height=1.5,
                ranges=ranges, backend=backend)
    return time.perf_counter() - t


def estimate_gravity(depth_m: np.ndarray, intrinsics: Intrinsics, *, missing: np.ndarray | None = None,
                     min_normals: int = MIN_GRAVITY_NORMALS, backend: str = "auto") -> np.ndarray:
    """Gravity (unit vector, camera frame, pointing down) by the reference's 45-then-15 degree scheme.

    Uses the normals of 21x21 plane fits. Raises GravityEstimateError when fewer than
    ``min_normals`` pixels have a normal (sparse or empty depth). backend: see :func:`hha`.
    """
    d = check_depth(depth_m, intrinsics).astype(np.float64, copy=False)
    mask = check_missing(missing, intrinsics.shape)
    path = hha_numba if hha_numba.use_numba(backend) else hha_float64
    return path.estimate_gravity(d, intrinsics, mask, min_normals)
