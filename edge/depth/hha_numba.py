"""The exact ``gupta`` HHA with compiled kernels (edge.depth._kernels, numba), and the choice
between them and the numpy/cv2 path.

Same numbers as the numpy path of edge.depth.hha (bit-identical uint8 on the reference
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
from .gravity import (DOWN, ITERATIONS, STAGES_DEG, GravityEstimateError, GravityUnsupported, _update, check_support,
                      rotation_to_gravity)

from .hha import ANGLE_RADIUS, FLOOR_FALLBACK_CM, GRAVITY_RADIUS

BACKENDS = ("auto", "numba", "numpy")
#: how far g may move before the normals are classified again (see gravity_from_compact_normals)
GRAVITY_BAND = 0.03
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
        self.u_c = (np.arange(w, dtype=np.float64) - intr.cx) / intr.fx
        self.v_r = (np.arange(h, dtype=np.float64) - intr.cy) / intr.fy
        self.fx, self.fy = float(intr.fx), float(intr.fy)

    def fit_args(self, radius: int):
        return (self.inv, self.valid, self.filled, self.u_c, self.v_r, self.fx, self.fy, radius,
                _gamma_scale(radius))


def _estimate(p: _Prepared, min_normals: int) -> np.ndarray:
    if p.n_valid < min_normals:
        raise GravityEstimateError(f"gravity: only {p.n_valid} valid depth pixels (need {min_normals})")
    K = _kernels()
    n = p.inv.size
    nx, ny, nz = (p.ws.get(name, (n,)) for name in ("nx", "ny", "nz"))
    k = int(K.gravity_normals(*p.fit_args(GRAVITY_RADIUS), nx, ny, nz))
    if k < min_normals:
        raise GravityEstimateError(f"gravity: only {k} normals (need {min_normals})")
    g = gravity_from_compact_normals(nx, ny, nz, k, workspace=p.ws)
    check_support(np.stack([nx[:k], ny[:k], nz[:k]]), g)
    return g


def gravity_from_compact_normals(nx: np.ndarray, ny: np.ndarray, nz: np.ndarray, k: int,
                                 start=DOWN, band: float = GRAVITY_BAND,
                                 workspace: Workspace | None = None) -> np.ndarray:
    """The reference's 45-then-15 degree scheme over the first k unit normals (nx, ny, nz).

    As edge.depth.gravity.gravity_from_normals: a full (compiled) pass sums every normal whose
    class cannot change while g stays within ``band`` of the g it was classified for, and
    keeps the others as candidates; each iteration re-classifies only the candidates, and a
    new full pass runs when g has moved further than the band. An iteration in which no
    candidate changed class would reproduce the previous g, so the stage ends there."""
    K = _kernels()
    ws = workspace or Workspace()
    g = np.array(start, np.float64)
    near = ws.get("near", (k,), np.uint8)
    fixed = np.zeros(6)
    acc = np.zeros(6)
    # classified exactly in float64 here; the margin covers |n| = 1 +- rounding
    test_band = band + BAND_MARGIN
    for t in STAGES_DEG:
        cos_t, sin_t = math.cos(math.radians(t)), math.sin(math.radians(t))
        g_ref = None
        m = 0
        for _ in range(ITERATIONS):
            fresh = g_ref is None or float(np.linalg.norm(g - g_ref)) > band
            if fresh:
                g_ref = g.copy()
                m = int(K.gravity_split(nx, ny, nz, k, g_ref, cos_t, sin_t, test_band, fixed, near))
                cx, cy, cz = (ws.get(name, (m,)) for name in ("cand_x", "cand_y", "cand_z"))
                K.gravity_candidates(nx, ny, nz, k, near, cx, cy, cz)
                cls = ws.get("cand_class", (m,), np.int8)
                cls[:] = 2  # no class yet
            changed = K.gravity_candidate_pass(cx, cy, cz, m, g, cos_t, sin_t, cls, acc)
            if not changed and not fresh:
                break  # same classes -> same A -> same g for the rest of this stage
            xx, xy, xz, yy, yz, zz = fixed + acc
            g = _update(g, np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]))
    return g


def estimate_gravity(depth_m: np.ndarray, intr: Intrinsics, missing: np.ndarray | None,
                     min_normals: int, workspace: Workspace | None = None) -> np.ndarray:
    """edge.depth.hha.estimate_gravity on the compiled kernels (inputs already checked)."""
    return _estimate(_Prepared(depth_m, intr, missing, workspace or Workspace()), min_normals)


def gupta_image(depth_m: np.ndarray, intr: Intrinsics, gravity: np.ndarray | None,
                camera_height: float | None, missing: np.ndarray | None, min_normals: int,
                workspace: Workspace | None = None):
    """HHA uint8 (HxWx3, R disparity, G height, B angle) with the reference's constants.

    depth_m: float64 metres, checked; gravity: unit vector or None (estimated; raises
    GravityEstimateError when too sparse). Returns (image, gravity, estimated, all_invalid);
    an all-invalid frame gives (zeros, gravity as given, False, True).
    """
    ws = workspace or Workspace()
    p = _Prepared(depth_m, intr, missing, ws)
    h, w = depth_m.shape
    if p.n_filled == 0:
        return np.zeros((h, w, 3), np.uint8), gravity, False, True
    estimated = gravity is None
    g = _estimate(p, min_normals) if estimated else np.asarray(gravity, np.float64)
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
    return out, g, estimated, False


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
        gupta_image(depth, intr, None, None, missing, 10, ws)  # the gravity kernels
    except GravityUnsupported:
        pass  # a single plane does not determine "up"; the kernels have run
    gupta_image(depth, intr, np.array([0.0, 1.0, 0.0]), 1.5, None, 10, ws)
    return time.perf_counter() - t
