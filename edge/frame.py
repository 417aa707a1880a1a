"""The one frame type that flows through the stream graph.

Conventions (shared by every stage, documented in docs/recording-format.md):
- camera frame: x right, y down, z forward (optical axis), metres;
- pixel (u, v) is 0-based, column u, row v; intrinsics follow that origin;
- ``gravity`` is a unit vector in the camera frame pointing *down* (towards the earth);
- ``depth`` is camera z in metres, float32, NaN where invalid;
- ``pose`` is a 4x4 camera-to-world transform (world z up) when known.

Arrays a source hands out are read-only, so a stage can never corrupt what another
stage or a sink on a parallel edge is reading. Stages derive a new frame with
:meth:`Frame.derive`, which keeps seq, timestamps and geometry by construction.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np


class FrameError(ValueError):
    """A frame (or a part of it) has the wrong shape, dtype or units."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the depth/label grid, 0-based pixel origin."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise FrameError(f"intrinsics: fx and fy must be > 0, got fx={self.fx}, fy={self.fy}")
        if not (self.width > 0 and self.height > 0):
            raise FrameError(f"intrinsics: width and height must be > 0, got {self.width}x{self.height}")

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return (self.width, self.height)

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width), as numpy arrays are indexed."""
        return (self.height, self.width)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the same camera resampled to ``width`` x ``height``.

        Pixel centres map as u' + 0.5 = (u + 0.5) * sx, hence the half-pixel terms.
        """
        sx = width / self.width
        sy = height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "intrinsics") -> "Intrinsics":
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in d]
        if missing:
            raise FrameError(f"{where}: missing key(s) {', '.join(missing)}")
        origin = d.get("pixel_origin", 0)
        if origin not in (0, 1) or isinstance(origin, bool):
            raise FrameError(f"{where}.pixel_origin: expected 0 or 1, got {origin!r}")
        for k in ("width", "height"):
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 65535:
                raise FrameError(f"{where}.{k}: expected a whole number of pixels (1..65535), got {v!r}")
        for k in ("fx", "fy", "cx", "cy"):
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise FrameError(f"{where}.{k}: expected a finite number, got {v!r}")
        if d["fx"] <= 0 or d["fy"] <= 0:
            raise FrameError(f"{where}: focal lengths must be > 0, got fx {d['fx']!r}, fy {d['fy']!r}")
        return cls(
            fx=float(d["fx"]),
            fy=float(d["fy"]),
            cx=float(d["cx"]) - origin,
            cy=float(d["cy"]) - origin,
            width=int(d["width"]),
            height=int(d["height"]),
        )


def readonly(a: np.ndarray) -> np.ndarray:
    """Return ``a`` (or a view of it) with the write flag cleared."""
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


def _describe(a: Any) -> str:
    if isinstance(a, np.ndarray):
        return f"{a.dtype} array of shape {a.shape}"
    return type(a).__name__


def check_shape(a: np.ndarray, shape: tuple[int, int], where: str, against: str = "") -> None:
    """``a``'s first two axes are ``shape`` (HxW); ``against`` says what the size must match."""
    if a.shape[:2] != shape:
        raise FrameError(f"{where}: expected {shape[0]}x{shape[1]} (HxW){against}, got {a.shape[0]}x{a.shape[1]}")


def check_rgb(rgb: np.ndarray, shape: tuple[int, int], where: str = "rgb") -> None:
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise FrameError(f"{where}: expected uint8 HxWx3, got {_describe(rgb)}")
    check_shape(rgb, shape, where)


def check_depth_array(depth: Any, where: str = "depth", dtypes: tuple = (np.float32,)) -> np.ndarray:
    """An HxW array of metres in one of ``dtypes``, returned as it is."""
    if not isinstance(depth, np.ndarray) or depth.dtype not in dtypes or depth.ndim != 2:
        hint = (" (integer sensor units? divide by the depth scale first)"
                if isinstance(depth, np.ndarray) and depth.dtype.kind in "ui" else "")
        raise FrameError(f"{where}: expected float32 HxW metres, got {_describe(depth)}{hint}")
    return depth


def check_depth(depth: np.ndarray, shape: tuple[int, int], where: str = "depth") -> None:
    check_depth_array(depth, where)
    check_shape(depth, shape, where)


def check_labels(labels: np.ndarray, shape: tuple[int, int], where: str = "labels") -> None:
    if not isinstance(labels, np.ndarray) or labels.dtype != np.uint8 or labels.ndim != 2:
        raise FrameError(f"{where}: expected uint8 HxW class ids, got {_describe(labels)}")
    check_shape(labels, shape, where)


def unit_vector3(v: Any) -> np.ndarray | None:
    """v as a float64 unit 3-vector, or None when it is not a finite, non-zero 3-vector."""
    g = np.asarray(v, np.float64)
    n = float(np.linalg.norm(g)) if g.shape == (3,) else 0.0
    if g.shape != (3,) or not math.isfinite(n) or n < 1e-9:
        return None
    return g / n


def check_gravity(gravity: Any) -> np.ndarray | None:
    """Gravity in the camera frame as a unit vector, or None (unknown: to be estimated)."""
    if gravity is None:
        return None
    g = unit_vector3(np.asarray(gravity, np.float64).reshape(-1))
    if g is None:
        raise FrameError(f"gravity: expected a non-zero 3-vector in the camera frame, got {gravity!r}")
    return g


# Fields a stage may set with derive(); everything else is fixed at the source.
DERIVED_FIELDS = ("depth_clean", "hha", "labels", "confidence")


@dataclass(eq=False)
class Frame:
    seq: int
    t_capture_ns: int  # host monotonic clock at capture (time.monotonic_ns)
    t_wall_ns: int  # wall clock at capture (time.time_ns), for logs and recordings
    source_id: str
    intrinsics: Intrinsics
    rgb: np.ndarray
    depth: np.ndarray
    gravity: np.ndarray | None = None
    camera_height: float | None = None
    pose: np.ndarray | None = None
    gt_labels: np.ndarray | None = None
    # derived by stages
    depth_clean: np.ndarray | None = None
    hha: np.ndarray | None = None
    labels: np.ndarray | None = None
    confidence: np.ndarray | None = None
    # per-stage timing marks: stage name -> (start_ns, end_ns), monotonic; filled by the runner
    marks: dict[str, tuple[int, int]] = field(default_factory=dict)
    # per-stage CPU time of the stage's thread on this frame, ns; filled by the runner
    cpu_ns: dict[str, int] = field(default_factory=dict)
    # free-form flags a stage raises on this frame (e.g. "hha_all_invalid")
    flags: frozenset[str] = frozenset()

    @classmethod
    def create(
        cls,
        *,
        seq: int,
        source_id: str,
        intrinsics: Intrinsics,
        rgb: np.ndarray,
        depth: np.ndarray,
        t_capture_ns: int | None = None,
        t_wall_ns: int | None = None,
        gravity: Any = None,
        camera_height: float | None = None,
        pose: Any = None,
        gt_labels: np.ndarray | None = None,
    ) -> "Frame":
        """Validate and build a source frame; its arrays become read-only."""
        shape = intrinsics.shape
        check_rgb(rgb, shape)
        check_depth(depth, shape)
        if gt_labels is not None:
            check_labels(gt_labels, shape, "gt_labels")
        g = check_gravity(gravity)
        if g is not None:
            g = readonly(g)
        p = None
        if pose is not None:
            p = np.asarray(pose, dtype=np.float64)
            if p.shape != (4, 4):
                raise FrameError(f"pose: expected a 4x4 matrix, got shape {p.shape}")
            p = readonly(p)
        now_m, now_w = time.monotonic_ns(), time.time_ns()
        return cls(
            seq=int(seq),
            t_capture_ns=int(now_m if t_capture_ns is None else t_capture_ns),
            t_wall_ns=int(now_w if t_wall_ns is None else t_wall_ns),
            source_id=str(source_id),
            intrinsics=intrinsics,
            rgb=readonly(rgb),
            depth=readonly(depth),
            gravity=g,
            camera_height=None if camera_height is None else float(camera_height),
            pose=p,
            gt_labels=None if gt_labels is None else readonly(gt_labels),
        )

    @property
    def shape(self) -> tuple[int, int]:
        return self.intrinsics.shape

    @property
    def best_depth(self) -> np.ndarray:
        """depth_clean when a cleanup stage made it, else the source's depth."""
        return self.depth_clean if self.depth_clean is not None else self.depth

    def derive(self, *, flags: frozenset[str] | set[str] | None = None, **arrays: np.ndarray | None) -> "Frame":
        """A shallow copy with derived arrays set; seq, timestamps and geometry are kept.

        Only the fields in DERIVED_FIELDS may be set; the new arrays are made read-only.
        """
        bad = set(arrays) - set(DERIVED_FIELDS)
        if bad:
            raise FrameError(f"derive(): {sorted(bad)} cannot be changed by a stage (allowed: {', '.join(DERIVED_FIELDS)})")
        for name, a in arrays.items():
            if a is not None and (not isinstance(a, np.ndarray) or a.shape[:2] != self.shape):
                raise FrameError(f"{name}: expected an array of {self.shape[0]}x{self.shape[1]} (HxW), got {_describe(a)}")
        new = dataclasses.replace(self, **{k: (None if v is None else readonly(v)) for k, v in arrays.items()})
        new.marks = dict(self.marks)
        new.cpu_ns = dict(self.cpu_ns)
        if flags:
            new.flags = self.flags | frozenset(flags)
        return new
