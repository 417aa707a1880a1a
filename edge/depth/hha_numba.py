"""The exact ``gupta`` HHA with compiled kernels (edge.depth._kernels, numba), and the choice
between them and the numpy/cv2 path.

Same numbers as the numpy path, edge.depth.hha_float64 (bit-identical uint8 on the reference
frames; gravity equal to ~1e-13), several times faster on one thread. numba is imported on
the first call that needs it, never at import time: ``import edge`` and ``arborseg run
--help`` stay light, and a machine without numba runs the numpy path.

Backends: "auto" (numba when importable and ARBORSEG_NO_NUMBA is unset or "0"), "numba"
(an error if it is not importable), "numpy".
"""
from __future__ import annotations

import math
import os
import time

import numpy as np

from ..frame import Intrinsics
from .gravity import GravityUnsupported, estimate_from_normals, require_count, rotation_to_gravity
from .normals import pixel_rays
from .shared import ANGLE_RADIUS, FLOOR_FALLBACK_CM, GRAVITY_RADIUS, HhaRanges

BACKENDS = ("auto", "numba", "numpy")
#: the candidate band is classified exactly in float64 here; this margin covers |n| = 1 +- rounding
BAND_MARGIN = 1e-9
NO_NUMBA_ENV = "ARBORSEG_NO_NUMBA"

_import_error: list[str] = []  # why numba could not be imported (filled on the first failed try)


def _kernels():
    from . import _kernels

    return _kernels


def numba_available() -> bool:
    """Whether the compiled kernels can be used (numba importable, not switched off by the env)."""
    if os.environ.get(NO_NUMBA_ENV, "0") not in ("", "0"):
        return False
    if _import_error:
        return False
    try:
        _kernels()
    except ImportError as exc:
        _import_error.append(str(exc))
        return False
    return True


def use_numba(backend: str) -> bool:
    """Resolve a backend name to "use the compiled kernels or not"."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "numpy":
        return False
    if backend == "numba":
        if os.environ.get(NO_NUMBA_ENV, "0") not in ("", "0"):
            raise RuntimeError(f"backend: 'numba' requested but {NO_NUMBA_ENV}={os.environ[NO_NUMBA_ENV]} is set")
        try:
            _kernels()
        except ImportError as exc:
            raise RuntimeError(f"backend: 'numba' requested but numba cannot be imported ({exc}); "
                               "pip install numba, or use backend='numpy'") from None
        return True
    return numba_available()


def _gamma_scale(radius: int) -> float:
    """gamma of a full window = t_1 * s_dd / k^2 (see normals.local_plane_fit)."""
    k = 2 * radius + 1
    ramp = np.arange(-radius, radius + 1, dtype=np.float64)
    return float(k * (ramp @ ramp)) / float(k * k)


class Workspace:
    """Scratch buffers of the compiled path, kept from one frame to the next.

    About 10 MB per 640x480 frame; allocated afresh each frame, glibc hands them back to
    the OS at the end of the call and the next frame page-faults them in again (~2,000
    faults, several ms on a small machine). A stage or a benchmark holds one Workspace and
    passes it to every call; one workspace serves one thread at a time.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype=np.float64) -> np.ndarray:
        """A C-contiguous buffer of that shape; its storage grows, never shrinks."""
        n = math.prod(shape)
        a = self._buffers.get(name)
        if a is None or a.size < n or a.dtype != np.dtype(dtype):
            a = self._buffers[name] = np.empty(n, dtype)
        return a[:n].reshape(shape)


class _Prepared:
    """Per-frame inputs shared by both window sizes."""

    def __init__(self, depth_m: np.ndarray, intr: Intrinsics, missing: np.ndarray | None, ws: Workspace):
        K = _kernels()
        h, w = depth_m.shape
        self.ws = ws
        self.depth_m = np.ascontiguousarray(depth_m, np.float64)
        self.inv = ws.get("inv", (h, w))
        self.valid = ws.get("valid", (h, w), bool)
        self.filled = ws.get("filled", (h, w), bool)
        use_missing = missing is not None
        m = np.ascontiguousarray(missing, bool) if use_missing else np.zeros((1, 1), bool)
        n_valid, n_filled = K.prepare(self.depth_m, m, use_missing, self.inv, self.valid, self.filled)
        self.n_valid, self.n_filled = int(n_valid), int(n_filled)
        self.u_c, self.v_r = pixel_rays(intr)
        self.fx, self.fy = float(intr.fx), float(intr.fy)

    def fit_args(self, radius: int):
        return (self.inv, self.valid, self.filled, self.u_c, self.v_r, self.fx, self.fy, radius,
                _gamma_scale(radius))


def _estimate(p: _Prepared, min_normals: int) -> np.ndarray:
    require_count(p.n_valid, min_normals, "valid depth pixels")
    K = _kernels()
    n = p.inv.size
    nx, ny, nz = (p.ws.get(name, (n,)) for name in ("nx", "ny", "nz"))
    k = int(K.gravity_normals(*p.fit_args(GRAVITY_RADIUS), nx, ny, nz))
    return estimate_from_normals(np.stack([nx[:k], ny[:k], nz[:k]]), min_normals,
                                 classifier=CompiledBands(nx, ny, nz, k, p.ws))


class CompiledBands:
    """The two passes of edge.depth.gravity.iterate on the compiled kernels, over the first k
    unit normals (nx, ny, nz): a fused full pass sums every normal whose class cannot change
    while g stays within the band and compacts the others (candidates); the candidate pass
    re-classifies only those."""

    def __init__(self, nx: np.ndarray, ny: np.ndarray, nz: np.ndarray, k: int, workspace: Workspace) -> None:
        self.K = _kernels()
        self.nx, self.ny, self.nz, self.k, self.ws = nx, ny, nz, k, workspace
        self.near = workspace.get("near", (k,), np.uint8)
        self.fixed = np.zeros(6)
        self.acc = np.zeros(6)

    def classify_all(self, g_ref, cos_t, sin_t, band):
        K, ws = self.K, self.ws
        m = int(K.gravity_split(self.nx, self.ny, self.nz, self.k, g_ref, cos_t, sin_t, band + BAND_MARGIN,
                                self.fixed, self.near))
        self.m = m
        self.cand = tuple(ws.get(name, (m,)) for name in ("cand_x", "cand_y", "cand_z"))
        K.gravity_candidates(self.nx, self.ny, self.nz, self.k, self.near, *self.cand)
        self.cls = ws.get("cand_class", (m,), np.int8)
        self.cls[:] = 2  # no class yet

    def reclassify(self, g, cos_t, sin_t):
        return bool(self.K.gravity_candidate_pass(*self.cand, self.m, g, cos_t, sin_t, self.cls, self.acc))

    def matrix(self):
        xx, xy, xz, yy, yz, zz = self.fixed + self.acc
        return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])


def estimate_gravity(depth_m: np.ndarray, intr: Intrinsics, missing: np.ndarray | None,
                     min_normals: int, workspace: Workspace | None = None) -> np.ndarray:
    """edge.depth.hha.estimate_gravity on the compiled kernels (inputs already checked)."""
    return _estimate(_Prepared(depth_m, intr, missing, workspace or Workspace()), min_normals)


def encode(depth_m: np.ndarray, intrinsics: Intrinsics, encoding: str, gravity: np.ndarray | None,
           camera_height: float | None, ranges: HhaRanges | None, missing: np.ndarray | None,
           min_gravity_normals: int, workspace: Workspace | None = None):
    """``gupta`` (HxWx3 uint8, R disparity, G height, B angle, the reference's constants) of
    checked inputs -> (image, or None when no pixel has depth; gravity; estimated).

    gravity: unit vector or None (estimated; raises GravityEstimateError when too sparse).
    """
    if encoding != "gupta":
        raise ValueError(f"encoding: the compiled path computes gupta only, got {encoding!r}")
    ws = workspace or Workspace()
    p = _Prepared(depth_m.astype(np.float64, copy=False), intrinsics, missing, ws)
    h, w = depth_m.shape
    if p.n_filled == 0:
        return None, gravity, False
    estimated = gravity is None
    g = _estimate(p, min_gravity_normals) if estimated else np.asarray(gravity, np.float64)
    K = _kernels()
    angle = ws.get("nx", (h, w))  # the 21x21 normals are done with: reuse their storage
    K.angle_cosines(*p.fit_args(ANGLE_RADIUS), g, angle)
    np.arccos(angle, out=angle)
    r = rotation_to_gravity(g)
    use_h = camera_height is not None
    out = np.empty((h, w, 3), np.uint8)  # the caller keeps it: never a workspace buffer
    K.encode_channels(p.depth_m, angle, p.u_c, p.v_r, float(r[0, 1]), float(r[1, 1]), float(r[2, 1]),
                      100.0 * float(camera_height) if use_h else 0.0, use_h,
                      FLOOR_FALLBACK_CM[0], FLOOR_FALLBACK_CM[1], out)
    return out, g, estimated


def warm_up() -> float:
    """Compile (or load from numba's cache) every kernel on a tiny frame; returns seconds taken.
    Call before timing, or in a stage's open(), so the first live frame does not pay for it."""
    t = time.perf_counter()
    w, h = 48, 40
    intr = Intrinsics(40.0, 40.0, (w - 1) / 2, (h - 1) / 2, w, h)
    rows = np.arange(h, dtype=np.float64)[:, None]
    depth = np.broadcast_to(2.0 + 0.01 * rows, (h, w)).copy()  # a slanted plane
    depth[:4, :6] = np.nan
    missing = np.zeros((h, w), bool)
    missing[10:14, 10:14] = True
    ws = Workspace()
    try:
        encode(depth, intr, "gupta", None, None, None, missing, 10, ws)  # the gravity kernels
    except GravityUnsupported:
        pass  # a single plane does not determine "up"; the kernels have run
    encode(depth, intr, "gupta", np.array([0.0, 1.0, 0.0]), 1.5, None, None, 10, ws)
    return time.perf_counter() - t
