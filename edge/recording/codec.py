"""Pure conversions between frame arrays and the PNG files of a recording."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..frame import FrameError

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


def encode_png(img: np.ndarray, level: int = 1) -> bytes:
    """RGB uint8 HxWx3, or single-channel uint8/uint16 HxW, to PNG bytes."""
    # One row filter per kind of image instead of libpng's per-row search over all five (the
    # search is most of the encode time), and Z_RLE: after the row filter an image is mostly runs
    # of equal bytes, which run-length matching finds at once (docs/benchmarks.md, "PNG encoding"):
    # - colour: Sub (each pixel minus its left neighbour), 0.42-0.60x the search's encode time at
    #   0.95-1.07x its size on rendered trees and a camera photo;
    # - label maps: Up, which turns every row that repeats the one above into zeros; 0.30-0.45x
    #   the time, sizes within 3 %, and 28-50 % smaller than without Z_RLE;
    # - depth: Paeth, which predicts its smooth gradients; 0.67-0.84x the time, within 3 %.
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)
        filt = cv2.IMWRITE_PNG_FILTER_SUB
    else:
        filt = cv2.IMWRITE_PNG_FILTER_UP if img.dtype == np.uint8 else cv2.IMWRITE_PNG_FILTER_PAETH
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(level), cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
              cv2.IMWRITE_PNG_FILTER, filt]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), params)
    if not ok:
        raise FrameError(f"PNG encoding failed for an array of {img.dtype} {img.shape}")
    return buf.tobytes()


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
    where = str(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RecordingError(f"{where}: missing file") from None
    except OSError as exc:
        raise RecordingError(f"{where}: cannot read ({exc.strerror})") from None
    return decode_png(data, where, kind=kind)
