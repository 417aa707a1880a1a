"""The zenoh wire schema (docs/zenoh-schema.md): keys, encodings, attachments, payloads.

Pure functions on bytes and numpy arrays; nothing here imports zenoh, so a schema change
is tested without a session. Bump SCHEMA_VERSION on any incompatible change and say what
changed in docs/zenoh-schema.md.
"""
from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from ..recording.codec import decode_png, encode_png

SCHEMA_VERSION = 1
PREFIX = "arborseg"

LABELS, MASKED_DEPTH, OVERLAY, STATS = "labels", "masked_depth", "overlay", "stats"
COLOR, DEPTH = "color", "depth"
STREAMS = (LABELS, MASKED_DEPTH, OVERLAY, STATS, COLOR, DEPTH)
#: streams sent together at the preview rate (overlay_hz), all of the same frame
PREVIEWS = (OVERLAY, COLOR, DEPTH)
INFO = "info"

#: zenoh encoding string of each stream ("mime;schema")
ENCODINGS = {
    LABELS: "image/png;arborseg.labels.u8",
    MASKED_DEPTH: "image/png;arborseg.depth.u16.mm",
    OVERLAY: "image/jpeg",
    STATS: "application/json;arborseg.stats",
    COLOR: "image/jpeg;arborseg.color",
    DEPTH: "image/png;arborseg.depth.u16.mm",
    INFO: "application/json;arborseg.info",
}

# A key chunk must not contain what zenoh gives meaning to (/, *, $, ?, #) nor spaces.
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


class SchemaError(ValueError):
    """A sample does not follow the schema; the message names the key and what was expected."""


def check_chunk(what: str, value: str) -> None:
    if not _CHUNK.match(value or ""):
        raise ValueError(f"{what}: expected letters, digits, '_', '-' or '.', got {value!r}")


def key(robot: str, camera: str, stream: str) -> str:
    return f"{PREFIX}/{robot}/{camera}/{stream}"


def liveliness_key(robot: str, camera: str) -> str:
    """The key of the liveliness token a publishing edge holds: arborseg/<robot>/<camera>."""
    return f"{PREFIX}/{robot}/{camera}"


def stream_of(key_expr: str) -> str:
    """The last chunk of a sample's key: its stream name."""
    return str(key_expr).rsplit("/", 1)[-1]


def parse_key(key_expr: str) -> tuple[str, str, str]:
    """(robot, camera, stream) of a sample's key arborseg/<robot>/<camera>/<stream>."""
    parts = str(key_expr).split("/")
    if len(parts) != 4 or parts[0] != PREFIX or not all(_CHUNK.match(c) for c in parts[1:]):
        raise SchemaError(f"{str(key_expr)[:200]!r}: expected a key {PREFIX}/<robot>/<camera>/<stream>")
    return parts[1], parts[2], parts[3]


@dataclass(frozen=True)
class Attachment:
    """What every sample carries besides its payload (JSON in the zenoh attachment)."""

    seq: int
    t_capture_ns: int  # host wall clock (Unix epoch, ns) when the edge captured (or read) the frame
    width: int
    height: int
    classes: str  # class table id, e.g. "tree6/v1"
    model: str  # model id, "ground-truth" for replayed labels, "" if none
    stream: str
    t_publish_ns: int = 0  # host wall clock at publish
    t_source_ns: int = 0  # the source's own wall-clock stamp (a replay's recorded time)
    schema: int = SCHEMA_VERSION

    def to_bytes(self) -> bytes:
        return json.dumps(asdict(self), separators=(",", ":")).encode()

    @classmethod
    def from_bytes(cls, data: bytes | None, where: str) -> "Attachment":
        if data is None:
            raise SchemaError(f"{where}: sample has no attachment (expected the JSON header of schema v{SCHEMA_VERSION})")
        d = _loads(data, f"{where}: attachment")
        if not isinstance(d, dict):
            raise SchemaError(f"{where}: attachment must be a JSON object, got {type(d).__name__}")
        version = d.get("schema")
        if version != SCHEMA_VERSION:
            raise SchemaError(f"{where}: attachment schema {version!r}, this code reads schema {SCHEMA_VERSION}")
        required = ("seq", "t_capture_ns", "width", "height", "classes", "model", "stream")
        missing = [k for k in required if k not in d]
        if missing:
            raise SchemaError(f"{where}: attachment lacks {', '.join(missing)}")
        try:
            att = cls(seq=int(d["seq"]), t_capture_ns=int(d["t_capture_ns"]), width=int(d["width"]),
                       height=int(d["height"]), classes=str(d["classes"]), model=str(d["model"]),
                       stream=str(d["stream"]), t_publish_ns=int(d.get("t_publish_ns", 0)),
                       t_source_ns=int(d.get("t_source_ns", 0)), schema=version)
        except (TypeError, ValueError, OverflowError) as exc:
            raise SchemaError(f"{where}: attachment has a value of the wrong type ({exc})") from None
        # 0x0 and seq -1: a sample that belongs to no frame (the stats stream)
        if not (0 <= att.width <= MAX_SIDE and 0 <= att.height <= MAX_SIDE) or att.seq < -1:
            raise SchemaError(f"{where}: attachment has {att.width}x{att.height} pixels, seq {att.seq} "
                              f"(expected 0..{MAX_SIDE} per side, seq >= -1)")
        return att


# -- payloads -------------------------------------------------------------------------------
def encode_labels(labels: np.ndarray, level: int = 1) -> bytes:
    """Class ids (uint8 HxW) as a lossless 8-bit grayscale PNG."""
    if labels.dtype != np.uint8 or labels.ndim != 2:
        raise SchemaError(f"labels: expected uint8 HxW class ids, got {labels.dtype} {labels.shape}")
    return encode_png(labels, level)


def decode_labels(data: bytes, where: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    img = _png(data, where, "label8")
    _check_shape(img, where, shape)
    return img


def encode_depth_mm(depth_mm: np.ndarray, level: int = 1) -> bytes:
    if depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
        raise SchemaError(f"masked_depth: expected uint16 HxW millimetres, got {depth_mm.dtype} {depth_mm.shape}")
    return encode_png(depth_mm, level)


def decode_depth_mm(data: bytes, where: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    img = _png(data, where, "depth16")
    _check_shape(img, where, shape)
    return img


def encode_jpeg(rgb: np.ndarray, quality: int = 80) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise SchemaError(f"overlay: JPEG encoding failed for {rgb.dtype} {rgb.shape}")
    return buf.tobytes()


def decode_jpeg(data: bytes, where: str) -> np.ndarray:
    if not bytes(data[:2]) == b"\xff\xd8":
        raise SchemaError(f"{where}: not a JPEG (expected the FF D8 start marker)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise SchemaError(f"{where}: corrupt JPEG (decoder failed)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_json(doc: dict[str, Any]) -> bytes:
    return json.dumps(doc, separators=(",", ":")).encode()


#: the largest image side a sample may announce
MAX_SIDE = 16384
#: a header or document nested deeper than this is refused (Python's parser would recurse
#: until RecursionError)
MAX_JSON_BYTES = 1 << 20


def _loads(data: bytes, what: str) -> Any:
    """JSON from bytes, every failure a SchemaError: not UTF-8, not JSON, too large or too deep."""
    raw = bytes(data)
    if len(raw) > MAX_JSON_BYTES:
        raise SchemaError(f"{what}: {len(raw)} bytes of JSON, more than {MAX_JSON_BYTES}")
    try:
        return json.loads(raw.decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SchemaError(f"{what} is not UTF-8 JSON ({exc})") from None
    except RecursionError:
        raise SchemaError(f"{what}: JSON nested too deeply") from None


def decode_json(data: bytes, where: str) -> dict[str, Any]:
    d = _loads(data, f"{where}: payload")
    if not isinstance(d, dict):
        raise SchemaError(f"{where}: expected a JSON object, got {type(d).__name__}")
    if d.get("schema") != SCHEMA_VERSION:
        raise SchemaError(f"{where}: schema {d.get('schema')!r}, this code reads schema {SCHEMA_VERSION}")
    return d


def info_document(robot: str, camera: str, intrinsics: dict[str, Any] | None, classes: dict[str, Any],
                  model: str, depth_scale: float) -> dict[str, Any]:
    """The reply to a query on arborseg/<robot>/<camera>/info."""
    return {
        "schema": SCHEMA_VERSION,
        "robot": robot,
        "camera": camera,
        # None until the first frame tells the geometry
        "intrinsics": None if intrinsics is None else {**intrinsics, "pixel_origin": 0},
        "classes": classes,
        "palette": classes["palette"],
        "model": model,
        "depth_scale": depth_scale,
        "streams": {s: {"key": key(robot, camera, s), "encoding": ENCODINGS[s]} for s in STREAMS},
    }


def _png(data: bytes, where: str, kind: str) -> np.ndarray:
    try:
        return decode_png(bytes(data), where, kind=kind)
    except ValueError as exc:
        raise SchemaError(str(exc)) from None


def _check_shape(img: np.ndarray, where: str, shape: tuple[int, int] | None) -> None:
    if shape is not None and img.shape[:2] != tuple(shape):
        raise SchemaError(f"{where}: image is {img.shape[0]}x{img.shape[1]} (HxW), the attachment says "
                          f"{shape[0]}x{shape[1]}")


def encode_png_rgb(rgb: np.ndarray, level: int = 1) -> bytes:
    """An RGB image as PNG (the ground station saves received overlays this way)."""
    return encode_png(rgb, level)
