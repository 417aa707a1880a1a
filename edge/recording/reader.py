"""Readers: the project's own recording format and TUM RGB-D sequences.

Both validate as they go and name the first bad frame (file and reason). With
``skip_bad=True`` bad frames are skipped and counted in ``.bad`` instead.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from ..classes import SIX, VOID, ClassTable, table_from_dict
from ..frame import Frame, FrameError, Intrinsics
from ..readfile import read_bytes
from .codec import RecordingError, png16_to_depth, read_png
from .writer import FORMAT

REQUIRED = ("seq", "t_capture_ns", "t_wall_ns", "rgb", "depth")


@dataclass
class BadFrame:
    where: str
    reason: str


@dataclass
class RecordedFrame:
    frame: Frame
    pred: np.ndarray | None
    entry: dict


@dataclass
class RecordingReader:
    path: Path
    skip_bad: bool = False
    bad: list[BadFrame] = field(default_factory=list)
    torn_tail: bool = False

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        meta_path = self.path / "meta.json"
        if not self.path.is_dir():
            raise RecordingError(f"{self.path}: not a directory")
        data = read_bytes(meta_path, RecordingError, missing=f"missing file (is {self.path} a recording?)")
        try:
            self.meta = json.loads(data.decode())
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{meta_path}: not JSON ({exc.msg} at line {exc.lineno})") from None
        except UnicodeDecodeError as exc:
            raise RecordingError(f"{meta_path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
        if not isinstance(self.meta, dict):
            raise RecordingError(f"{meta_path}: expected a JSON object, got {type(self.meta).__name__}")
        try:
            self._read_meta(meta_path)
        except RecordingError:
            raise
        except (TypeError, ValueError, AttributeError, KeyError, OverflowError) as exc:
            # a value of the wrong JSON type (a string for a number, a list for an object)
            raise RecordingError(f"{meta_path}: malformed ({type(exc).__name__}: {exc})") from None
        self._root = self.path.resolve()
        self.entries = self._load_index()

    def _read_meta(self, meta_path: Path) -> None:
        if self.meta.get("format") != FORMAT:
            raise RecordingError(f"{meta_path}: format is {self.meta.get('format')!r}, expected {FORMAT!r}")
        try:
            self.intrinsics = Intrinsics.from_dict(self.meta["intrinsics"], f"{meta_path}: intrinsics")
            self.depth_scale = self.meta["depth_scale"]
            if isinstance(self.depth_scale, bool) or not isinstance(self.depth_scale, (int, float)) \
                    or not math.isfinite(self.depth_scale) or self.depth_scale <= 0:
                raise RecordingError(f"{meta_path}: depth_scale: PNG units per metre must be a number > 0 "
                                     f"(1000 = mm), got {self.depth_scale!r}")
            self.depth_scale = float(self.depth_scale)
        except KeyError as exc:
            raise RecordingError(f"{meta_path}: missing key {exc.args[0]!r}") from None
        except FrameError as exc:
            raise RecordingError(str(exc)) from None
        self.classes: ClassTable = table_from_dict(self.meta["classes"]) if "classes" in self.meta else SIX
        self.source_id = str(self.meta.get("source_id", self.path.name))

    def _load_index(self) -> list[dict]:
        index = self.path / "frames.jsonl"
        data = read_bytes(index, RecordingError)
        lines = data.split(b"\n")
        # A last line without newline is a write cut short by a crash: not an error.
        if lines and lines[-1] != b"":
            self.torn_tail = True
        lines = lines[:-1]
        entries = []
        for no, raw in enumerate(lines, 1):
            if not raw.strip():
                continue
            where = f"{index}:{no}"
            try:
                e = json.loads(raw)
                if not isinstance(e, dict):
                    raise ValueError("not a JSON object")
                missing = [k for k in REQUIRED if k not in e]
                if missing:
                    raise ValueError(f"missing key(s) {', '.join(missing)}")
            except (ValueError, UnicodeDecodeError) as exc:
                self._bad(where, f"bad index line: {exc}")
                continue
            e["_where"] = where
            entries.append(e)
        return entries

    def _bad(self, where: str, reason: str) -> None:
        if not self.skip_bad:
            raise RecordingError(f"{where}: {reason}")
        self.bad.append(BadFrame(where, reason))

    def __len__(self) -> int:
        return len(self.entries)

    def load(self, i: int) -> RecordedFrame:
        """Load entry ``i``; raises RecordingError naming the file on bad data."""
        try:
            return self._load(self.entries[i])
        except RecordingError:
            raise
        except (TypeError, ValueError, AttributeError, KeyError, OverflowError) as exc:
            e = self.entries[i]
            raise RecordingError(f"{e['_where']}: malformed index entry ({type(exc).__name__}: {exc})") from None

    def _file(self, e: dict, key: str) -> Path:
        """The path of an index entry's file, which must lie inside the recording."""
        rel = e[key]
        if not isinstance(rel, str) or not rel:
            raise RecordingError(f"{e['_where']}: {key}: expected a file name inside the recording, got {rel!r}")
        p = (self.path / rel).resolve()
        if not p.is_relative_to(self._root):
            raise RecordingError(f"{e['_where']}: {key}: {rel!r} lies outside the recording {self.path}")
        return p

    def _labels(self, e: dict, key: str) -> np.ndarray | None:
        if not e.get(key):
            return None
        lab = read_png(self._file(e, key), "label8")
        k = len(self.classes.names)
        bad = (lab >= k) & (lab != VOID)
        if bad.any():
            raise RecordingError(f"{e['_where']}: {key}: class id {int(lab[bad].max())} is not in the recording's "
                                 f"table {self.classes.id} ({k} classes, void {VOID})")
        return lab

    def _load(self, e: dict) -> RecordedFrame:
        rgb = read_png(self._file(e, "rgb"), "rgb")
        depth = png16_to_depth(read_png(self._file(e, "depth"), "depth16"), self.depth_scale)
        labels = self._labels(e, "labels")
        pred = self._labels(e, "pred")
        pose = np.asarray(e["pose"], np.float64) if e.get("pose") is not None else None
        try:
            frame = Frame.create(
                seq=int(e["seq"]),
                t_capture_ns=int(e["t_capture_ns"]),
                t_wall_ns=int(e["t_wall_ns"]),
                source_id=self.source_id,
                intrinsics=self.intrinsics,
                rgb=rgb,
                depth=depth,
                gravity=e.get("gravity"),
                camera_height=e.get("camera_height"),
                pose=pose,
                gt_labels=labels,
            )
            if pred is not None and pred.shape != self.intrinsics.shape:
                raise FrameError(f"pred: expected {self.intrinsics.height}x{self.intrinsics.width}, got {pred.shape}")
        except FrameError as exc:
            raise RecordingError(f"{e['_where']} (seq {e['seq']}): {exc}") from None
        return RecordedFrame(frame, pred, e)

    def __iter__(self) -> Iterator[RecordedFrame]:
        for i in range(len(self.entries)):
            try:
                yield self.load(i)
            except RecordingError as exc:
                self._bad(self.entries[i]["_where"], str(exc))


# -- TUM RGB-D ---------------------------------------------------------------------------
# Published calibrations of the TUM RGB-D benchmark (0-based pixel origin, 640x480).
TUM_CAMERAS = {
    "default": (525.0, 525.0, 319.5, 239.5),
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}
TUM_DEPTH_SCALE = 5000.0


def _read_list(path: Path) -> list[tuple[float, str]]:
    text = read_bytes(path, RecordingError, missing="missing file (a TUM sequence has rgb.txt and depth.txt)").decode()
    out = []
    for no, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError):
            raise RecordingError(f"{path}:{no}: expected 'timestamp filename', got {line!r}") from None
    return out


def _quat_pose(t: list[float]) -> np.ndarray:
    tx, ty, tz, qx, qy, qz, qw = t
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
    r = np.array([
        [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
        [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
        [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
    ])
    p = np.eye(4)
    p[:3, :3] = r
    p[:3, 3] = (tx, ty, tz)
    return p


@dataclass
class TumReader:
    """A TUM RGB-D sequence: rgb.txt + depth.txt (+ groundtruth.txt), depth PNG scale 5000.

    RGB and depth are associated by nearest timestamp within ``max_dt`` seconds.
    """

    path: Path
    camera: str = "default"
    max_dt: float = 0.02
    skip_bad: bool = False
    bad: list[BadFrame] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if self.camera not in TUM_CAMERAS:
            raise RecordingError(f"TUM camera {self.camera!r} unknown; choose one of {', '.join(TUM_CAMERAS)}")
        rgb = _read_list(self.path / "rgb.txt")
        depth = _read_list(self.path / "depth.txt")
        if not rgb or not depth:
            raise RecordingError(f"{self.path}: rgb.txt or depth.txt lists no frames")
        dt = np.array([t for t, _ in depth])
        self.pairs: list[tuple[float, str, str]] = []
        for t, f in rgb:
            j = int(np.argmin(np.abs(dt - t)))
            if abs(dt[j] - t) <= self.max_dt:
                self.pairs.append((t, f, depth[j][1]))
        self.poses: list[tuple[float, np.ndarray]] = []
        gt = self.path / "groundtruth.txt"
        if gt.exists():
            for no, line in enumerate(gt.read_text().splitlines(), 1):
                if line.strip() and not line.startswith("#"):
                    v = [float(x) for x in line.split()]
                    if len(v) != 8:
                        raise RecordingError(f"{gt}:{no}: expected 'timestamp tx ty tz qx qy qz qw'")
                    self.poses.append((v[0], _quat_pose(v[1:])))
        fx, fy, cx, cy = TUM_CAMERAS[self.camera]
        self.intrinsics_base = (fx, fy, cx, cy)
        self.intrinsics: Intrinsics | None = None
        self.depth_scale = TUM_DEPTH_SCALE
        self.classes = SIX
        self.source_id = f"tum:{self.path.name}"

    def __len__(self) -> int:
        return len(self.pairs)

    def _pose_at(self, t: float) -> np.ndarray | None:
        if not self.poses:
            return None
        ts = np.array([p[0] for p in self.poses])
        j = int(np.argmin(np.abs(ts - t)))
        return self.poses[j][1] if abs(ts[j] - t) <= self.max_dt else None

    def load(self, i: int) -> RecordedFrame:
        t, frgb, fdep = self.pairs[i]
        rgb = read_png(self.path / frgb, "rgb")
        raw = read_png(self.path / fdep, "depth16")
        if raw.shape != rgb.shape[:2]:
            raise RecordingError(f"{self.path / fdep}: depth is {raw.shape[::-1]}, rgb is {rgb.shape[1::-1]}")
        if self.intrinsics is None:
            fx, fy, cx, cy = self.intrinsics_base
            self.intrinsics = Intrinsics(fx, fy, cx, cy, raw.shape[1], raw.shape[0])
        frame = Frame.create(
            seq=i,
            t_capture_ns=int(round(t * 1e9)),
            t_wall_ns=int(round(t * 1e9)),
            source_id=self.source_id,
            intrinsics=self.intrinsics,
            rgb=rgb,
            depth=png16_to_depth(raw, self.depth_scale),
            pose=self._pose_at(t),
        )
        return RecordedFrame(frame, None, {"seq": i, "rgb": frgb, "depth": fdep, "_where": f"{self.path}/rgb.txt[{i}]"})

    def __iter__(self) -> Iterator[RecordedFrame]:
        for i in range(len(self.pairs)):
            try:
                yield self.load(i)
            except RecordingError as exc:
                if not self.skip_bad:
                    raise
                self.bad.append(BadFrame(f"{self.path}[{i}]", str(exc)))


def open_recording(path: str | Path, fmt: str = "auto", skip_bad: bool = False, tum_camera: str = "default"):
    """Open a recording of either format; 'auto' looks for meta.json or rgb.txt."""
    p = Path(path)
    if fmt == "auto":
        if (p / "meta.json").exists():
            fmt = "arborseg"
        elif (p / "rgb.txt").exists():
            fmt = "tum"
        else:
            raise RecordingError(f"{p}: neither an arborseg recording (meta.json) nor a TUM sequence (rgb.txt)")
    if fmt == "arborseg":
        return RecordingReader(p, skip_bad=skip_bad)
    if fmt == "tum":
        return TumReader(p, camera=tum_camera, skip_bad=skip_bad)
    raise RecordingError(f"recording format {fmt!r} unknown; expected auto, arborseg or tum")
