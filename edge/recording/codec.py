"""Pure conversions between frame arrays and the PNG files of a recording."""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import deflate
import numpy as np

from ..frame import FrameError
from ..readfile import read_bytes

PNG_IEND = b"IEND\xaeB`\x82"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class RecordingError(ValueError):
    """A recording file is missing, truncated or of the wrong kind; the message names it."""


def depth_to_png16(depth_m: np.ndarray, scale: float) -> np.ndarray:
    """Metres (NaN = invalid) -> uint16 units of 1/scale m (0 = invalid).

    Values that do not fit 16 bits become 0 (invalid) rather than saturating: a
    saturated depth would be a false obstacle at 65 m.
    """
    d = np.asarray(depth_m, dtype=np.float64) * scale
    valid = np.isfinite(d) & (d > 0) & (d < 65535.5)
    out = np.zeros(d.shape, np.uint16)
    out[valid] = np.rint(d[valid]).astype(np.uint16)
    return out


def png16_to_depth(raw: np.ndarray, scale: float) -> np.ndarray:
    """uint16 units of 1/scale m -> float32 metres, 0 -> NaN."""
    d = raw.astype(np.float32) / np.float32(scale)
    d[raw == 0] = np.nan
    return d


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)))


def png_scanlines(img: np.ndarray) -> tuple[bytes, int, int]:
    """The filtered scanlines of a PNG of ``img`` (each row: its filter type byte, then the row),
    with the IHDR bit depth and colour type.

    One row filter per kind of image instead of libpng's per-row search over all five (the search
    is most of libpng's encode time): colour Sub (each byte minus the same channel of the pixel to
    its left), label maps and depth Up (each byte minus the one above: a row that repeats the one
    above becomes zeros, and depth varies smoothly down a column). docs/benchmarks.md, "PNG encoding".
    """
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8:
        rows, bpp, depth_bits, colour_type, filt = img.reshape(img.shape[0], -1), 3, 8, 2, 1
    elif img.ndim == 2 and img.dtype == np.uint8:
        rows, bpp, depth_bits, colour_type, filt = img, 1, 8, 0, 2
    elif img.ndim == 2 and img.dtype == np.uint16:
        rows = np.ascontiguousarray(img, dtype=">u2").view(np.uint8).reshape(img.shape[0], -1)
        bpp, depth_bits, colour_type, filt = 2, 16, 0, 2
    else:
        raise FrameError(f"PNG: expected RGB uint8 HxWx3 or uint8/uint16 HxW, got {img.dtype} {img.shape}")
    h, n = rows.shape
    out = np.empty((h, n + 1), np.uint8)
    out[:, 0] = filt
    if filt == 1:  # Sub; uint8 arithmetic wraps modulo 256 as PNG's filters do
        out[:, 1:bpp + 1] = rows[:, :bpp]
        np.subtract(rows[:, bpp:], rows[:, :-bpp], out=out[:, bpp + 1:])
    else:  # Up
        out[0, 1:] = rows[0]
        np.subtract(rows[1:], rows[:-1], out=out[1:, 1:])
    return out.tobytes(), depth_bits, colour_type


def encode_png(img: np.ndarray, level: int = 1) -> bytes:
    """RGB uint8 HxWx3, or single-channel uint8/uint16 HxW, to PNG bytes (``level`` 0-9: 0 stores,
    higher compresses harder).

    The scanlines are compressed with libdeflate: at level 1, 0.4x the time of zlib's fastest
    setting at a smaller size (docs/benchmarks.md, "PNG encoding")."""
    if not 0 <= int(level) <= 9:
        raise FrameError(f"PNG: compression level must be 0..9, got {level}")
    data, depth_bits, colour_type = png_scanlines(img)
    h, w = np.asarray(img).shape[:2]
    header = struct.pack(">IIBBBBB", w, h, depth_bits, colour_type, 0, 0, 0)
    return b"".join((PNG_MAGIC, _chunk(b"IHDR", header), _chunk(b"IDAT", deflate.zlib_compress(data, int(level))),
                     _chunk(b"IEND", b"")))


def decode_png(data: bytes, where: str, *, kind: str) -> np.ndarray:
    """Decode PNG bytes and check what ``kind`` of image it is.

    kind: 'rgb' (8-bit 3-channel, returned as RGB), 'depth16' (16-bit single channel)
    or 'label8' (8-bit single channel).
    """
    if not data.startswith(PNG_MAGIC):
        raise RecordingError(f"{where}: not a PNG file")
    # libpng decodes a truncated stream partially without failing; a complete PNG
    # ends with the IEND chunk, so check for it first.
    if not data.rstrip(b"\x00").endswith(PNG_IEND):
        raise RecordingError(f"{where}: truncated PNG (no IEND chunk)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RecordingError(f"{where}: corrupt PNG (decoder failed)")
    if kind == "rgb":
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
            raise RecordingError(f"{where}: expected an 8-bit RGB PNG, got {img.dtype} with shape {img.shape}")
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if kind == "depth16":
        if img.dtype != np.uint16 or img.ndim != 2:
            raise RecordingError(
                f"{where}: expected a 16-bit single-channel depth PNG, got {img.dtype} with shape {img.shape}"
            )
        return img
    if kind == "label8":
        if img.dtype != np.uint8 or img.ndim != 2:
            raise RecordingError(f"{where}: expected an 8-bit single-channel label PNG, got {img.dtype} with shape {img.shape}")
        return img
    raise ValueError(kind)


def read_png(path: Path, kind: str) -> np.ndarray:
    return decode_png(read_bytes(path, RecordingError), str(path), kind=kind)
