"""Crash-safe recording writer (format: docs/recording-format.md).

Order of operations per frame, so that a SIGKILL at any instant leaves a readable
recording missing at most the frame in flight:
1. each PNG is written to a hidden temporary name in its folder and renamed into place
   (rename is atomic on POSIX);
2. only then is the frame's index line appended to frames.jsonl in one write() and
   flushed (optionally fsync'ed).
A frame's files without an index line are ignored by the reader and overwritten on resume.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..atomic import atomic_write
from ..classes import SIX, ClassTable
from ..frame import Frame, Intrinsics
from .codec import RecordingError, depth_to_png16, encode_png

FORMAT = "arborseg-recording"
VERSION = 1
DIRS = ("rgb", "depth", "labels", "pred")


def frame_name(seq: int) -> str:
    return f"{seq:06d}.png"


def check_target(path: str | Path, mode: str) -> None:
    """Can a recording be written at ``path`` in ``mode`` (new | append)? RecordingError if not."""
    path = Path(path)
    if mode not in ("new", "append"):
        raise ValueError(f"mode must be 'new' or 'append', got {mode!r}")
    if path.exists() and not path.is_dir():
        raise RecordingError(f"{path}: is a file; a recording is a folder (choose another --out)")
    index = path / "frames.jsonl"
    if mode == "new" and index.exists() and index.stat().st_size > 0:
        raise RecordingError(f"{path}: already holds a recording (frames.jsonl); choose another --out or remove it")


def make_meta(intrinsics: Intrinsics, depth_scale: float, classes: ClassTable, producer: dict | None,
              source_id: str, extra: dict | None = None) -> dict:
    return {
        "format": FORMAT,
        "version": VERSION,
        "intrinsics": intrinsics.to_dict() | {"pixel_origin": 0},
        "depth_scale": depth_scale,
        "depth_units": f"1/{depth_scale:g} m per unit, 0 = invalid",
        "classes": classes.to_dict(),
        "source_id": source_id,
        "producer": producer or {"name": "arborseg", "version": __version__},
        "created_wall_ns": time.time_ns(),
        **(extra or {}),
    }


class RecordingWriter:
    """Append frames to a recording directory.

    mode 'new' refuses a directory that already holds an index; 'append' continues one
    (after a crash: a torn last index line is cut off first).
    """

    def __init__(
        self,
        path: str | Path,
        intrinsics: Intrinsics,
        *,
        depth_scale: float = 1000.0,
        classes: ClassTable = SIX,
        producer: dict | None = None,
        source_id: str = "",
        mode: str = "new",
        fsync: bool = False,
        png_level: int = 1,
        extra_meta: dict | None = None,
    ) -> None:
        self.path = Path(path)
        self.intrinsics = intrinsics
        self.depth_scale = float(depth_scale)
        self.fsync = fsync
        self.png_level = png_level
        self.frames_written = 0
        index = self.path / "frames.jsonl"
        check_target(self.path, mode)
        self.path.mkdir(parents=True, exist_ok=True)
        for d in DIRS:
            (self.path / d).mkdir(exist_ok=True)
        meta_path = self.path / "meta.json"
        if mode == "append" and meta_path.exists():
            try:
                old = json.loads(meta_path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise RecordingError(f"{meta_path}: not valid JSON ({exc}); cannot append to this recording") from None
            if not isinstance(old, dict):
                raise RecordingError(f"{meta_path}: expected a JSON object; cannot append to this recording")
            if old.get("intrinsics", {}) | {"pixel_origin": 0} != intrinsics.to_dict() | {"pixel_origin": 0}:
                raise RecordingError(f"{meta_path}: intrinsics differ from the frames being appended")
            self.meta = old
        else:
            self.meta = make_meta(intrinsics, self.depth_scale, classes, producer, source_id, extra_meta)
            atomic_write(meta_path, (json.dumps(self.meta, indent=2) + "\n").encode(), fsync=True)
        if mode == "append":
            _cut_torn_tail(index)
        # Files are numbered by position in the recording, not by the frame's seq: a source
        # restarted after a crash counts seq from 0 again, and must not overwrite frames.
        self._next = index.read_bytes().count(b"\n") if index.exists() else 0
        self._index = open(index, "ab")

    def write(self, frame: Frame, *, pred: np.ndarray | None = None, extra: dict[str, Any] | None = None) -> dict:
        """Write one frame; return its index entry."""
        if frame.shape != self.intrinsics.shape:
            raise RecordingError(
                f"{self.path}: frame {frame.seq} is {frame.shape[1]}x{frame.shape[0]}, recording is "
                f"{self.intrinsics.width}x{self.intrinsics.height}"
            )
        name = frame_name(self._next)
        entry: dict[str, Any] = {
            "seq": frame.seq,
            "t_capture_ns": frame.t_capture_ns,
            "t_wall_ns": frame.t_wall_ns,
            "rgb": f"rgb/{name}",
            "depth": f"depth/{name}",
        }
        atomic_write(self.path / entry["rgb"], encode_png(frame.rgb, self.png_level), self.fsync)
        atomic_write(self.path / entry["depth"], encode_png(depth_to_png16(frame.depth, self.depth_scale), self.png_level), self.fsync)
        if frame.gt_labels is not None:
            entry["labels"] = f"labels/{name}"
            atomic_write(self.path / entry["labels"], encode_png(frame.gt_labels, self.png_level), self.fsync)
        if pred is not None:
            entry["pred"] = f"pred/{name}"
            atomic_write(self.path / entry["pred"], encode_png(np.asarray(pred, np.uint8), self.png_level), self.fsync)
        if frame.gravity is not None:
            entry["gravity"] = [float(x) for x in frame.gravity]
        if frame.camera_height is not None:
            entry["camera_height"] = frame.camera_height
        if frame.pose is not None:
            entry["pose"] = [[float(x) for x in row] for row in frame.pose]
        if extra:
            entry.update(extra)
        self._index.write((json.dumps(entry, separators=(",", ":")) + "\n").encode())
        self._index.flush()
        if self.fsync:
            os.fsync(self._index.fileno())
        self.frames_written += 1
        self._next += 1
        return entry

    def flush(self) -> None:
        if not self._index.closed:
            self._index.flush()
            os.fsync(self._index.fileno())

    def close(self) -> None:
        if not self._index.closed:
            self.flush()
            self._index.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _cut_torn_tail(index: Path) -> None:
    """Drop a last line without its newline (a write cut short by a crash)."""
    if not index.exists():
        return
    data = index.read_bytes()
    if data and not data.endswith(b"\n"):
        keep = data.rfind(b"\n") + 1
        with open(index, "r+b") as f:
            f.truncate(keep)
