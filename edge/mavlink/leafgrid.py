"""The coarse leaf / wood / free grid and its TUNNEL byte layout (version 1).

A label image is cut into ``cols`` x ``rows`` cells (cell edges at round(k * W / cols),
round(k * H / rows)). Per cell: the fraction of its non-void pixels that are leaf, wood,
and neither ("free": ground, sky). A cell with only void pixels is unknown.

Wire format (docs/mavlink.md), TUNNEL.payload_type = PAYLOAD_TYPE (>= 32768, the range
MAV_TUNNEL_PAYLOAD_TYPE leaves for local and experimental use). A grid travels in as
many TUNNEL messages (chunks) as it needs, each at most 128 bytes:

    byte 0     version (1)
    byte 1     grid sequence number (frame seq mod 256; the chunks of one grid share it)
    byte 2     chunk index (0-based)
    byte 3     chunk count
    byte 4     cols
    byte 5     rows
    bytes 6-7  first cell index in this chunk, uint16 little-endian (row-major)
    bytes 8..  one byte per cell: high nibble = leaf, low nibble = wood, each in
               fifteenths (0..15, leaf + wood <= 15; free = 15 - leaf - wood);
               0xFF = unknown cell (not a valid leaf/wood pair)
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from ..classes import VOID

VERSION = 1
#: ArborSeg leaf grid, in the local/experimental range of MAV_TUNNEL_PAYLOAD_TYPE
PAYLOAD_TYPE = 32800
TUNNEL_MAX = 128
HEADER = struct.Struct("<BBBBBBH")
CELLS_PER_CHUNK = TUNNEL_MAX - HEADER.size
UNKNOWN = 0xFF
LEVELS = 15


class GridDecodeError(ValueError):
    """A TUNNEL payload is not a leaf-grid chunk this decoder understands."""


@dataclass(frozen=True)
class LeafGrid:
    """Per-cell fractions, rows x cols float arrays; NaN in every array where unknown."""

    leaf: np.ndarray
    wood: np.ndarray
    free: np.ndarray
    seq: int = 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.leaf.shape

    @property
    def known(self) -> np.ndarray:
        return np.isfinite(self.leaf)


def _edges(n_px: int, n_cells: int) -> np.ndarray:
    return np.round(np.arange(n_cells + 1) * (n_px / n_cells)).astype(np.intp)


def leaf_grid(labels: np.ndarray, cols: int, rows: int, wood_ids, leaf_ids, seq: int = 0) -> LeafGrid:
    """Fractions per cell of a uint8 label image (VOID pixels are not counted)."""
    h, w = labels.shape
    if not (1 <= cols <= min(w, 255) and 1 <= rows <= min(h, 255)):
        raise ValueError(f"grid: {cols}x{rows} cells does not fit a {w}x{h} image (1..255 per side, <= pixels)")
    col_of = np.searchsorted(_edges(w, cols), np.arange(w), side="right") - 1
    row_of = np.searchsorted(_edges(h, rows), np.arange(h), side="right") - 1
    cell = (row_of[:, None] * cols + col_of[None, :]).ravel()
    lab = labels.ravel()
    n = rows * cols
    total = np.bincount(cell, weights=(lab != VOID), minlength=n)
    leaf = np.bincount(cell, weights=np.isin(lab, list(leaf_ids)), minlength=n)
    wood = np.bincount(cell, weights=np.isin(lab, list(wood_ids)), minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        lf = np.where(total > 0, leaf / total, np.nan)
        wf = np.where(total > 0, wood / total, np.nan)
    ff = 1.0 - lf - wf
    return LeafGrid(lf.reshape(rows, cols), wf.reshape(rows, cols), ff.reshape(rows, cols), seq=seq)


def frame_fractions(labels: np.ndarray, wood_ids, leaf_ids) -> tuple[float, float]:
    """(leaf_frac, wood_frac) over the non-void pixels of the whole image (NaN if none)."""
    valid = int(np.count_nonzero(labels != VOID))
    if valid == 0:
        return math.nan, math.nan
    return (float(np.count_nonzero(np.isin(labels, list(leaf_ids)))) / valid,
            float(np.count_nonzero(np.isin(labels, list(wood_ids)))) / valid)


def quantize(grid: LeafGrid) -> np.ndarray:
    """One byte per cell, row-major (see the module doc)."""
    lf, wf = grid.leaf.ravel(), grid.wood.ravel()
    known = np.isfinite(lf)
    lq = np.rint(np.where(known, lf, 0) * LEVELS).astype(np.int64)
    wq = np.rint(np.where(known, wf, 0) * LEVELS).astype(np.int64)
    # rounding both up can overshoot 15: take the excess from the larger one
    over = np.maximum(lq + wq - LEVELS, 0)
    take_leaf = lq >= wq
    lq = lq - np.where(take_leaf, over, 0)
    wq = wq - np.where(take_leaf, 0, over)
    out = ((lq << 4) | wq).astype(np.uint8)
    out[~known] = UNKNOWN
    return out


def encode(grid: LeafGrid) -> list[bytes]:
    """The TUNNEL payloads (each <= 128 bytes) that carry ``grid``."""
    rows, cols = grid.shape
    cells = quantize(grid)
    n_chunks = max(1, math.ceil(cells.size / CELLS_PER_CHUNK))
    if n_chunks > 255:
        raise ValueError(f"grid: {cols}x{rows} needs {n_chunks} chunks, at most 255 fit the header")
    out = []
    for k in range(n_chunks):
        first = k * CELLS_PER_CHUNK
        part = cells[first:first + CELLS_PER_CHUNK]
        out.append(HEADER.pack(VERSION, grid.seq & 0xFF, k, n_chunks, cols, rows, first) + part.tobytes())
    return out


@dataclass(frozen=True)
class Chunk:
    seq: int
    index: int
    count: int
    cols: int
    rows: int
    first: int
    cells: bytes


def decode_chunk(payload: bytes) -> Chunk:
    """Parse one TUNNEL payload (pass only its payload_length bytes)."""
    payload = bytes(payload)
    if len(payload) < HEADER.size:
        raise GridDecodeError(f"leaf grid chunk: {len(payload)} bytes, the header alone is {HEADER.size}")
    version, seq, index, count, cols, rows, first = HEADER.unpack_from(payload)
    if version != VERSION:
        raise GridDecodeError(f"leaf grid chunk: version {version}, this decoder reads version {VERSION}")
    cells = payload[HEADER.size:]
    if not (count >= 1 and index < count and cols >= 1 and rows >= 1 and first + len(cells) <= cols * rows):
        raise GridDecodeError(f"leaf grid chunk: inconsistent header (chunk {index}/{count}, {cols}x{rows}, "
                              f"first {first}, {len(cells)} cells)")
    return Chunk(seq, index, count, cols, rows, first, cells)


def cells_to_grid(cells: np.ndarray, cols: int, rows: int, seq: int = 0) -> LeafGrid:
    c = np.asarray(cells, dtype=np.uint8)
    unknown = c == UNKNOWN
    lf = (c >> 4).astype(np.float64) / LEVELS
    wf = (c & 0x0F).astype(np.float64) / LEVELS
    bad = ~unknown & ((c >> 4) + (c & 0x0F) > LEVELS)
    if bad.any():
        raise GridDecodeError(f"leaf grid: cell {int(np.flatnonzero(bad)[0])} has leaf + wood > {LEVELS}")
    lf[unknown] = np.nan
    wf[unknown] = np.nan
    ff = 1.0 - lf - wf
    return LeafGrid(lf.reshape(rows, cols), wf.reshape(rows, cols), ff.reshape(rows, cols), seq=seq)


class GridAssembler:
    """Collects chunks; returns the whole grid when its last missing chunk arrives.

    A chunk of a newer grid (another sequence number) discards an incomplete older one,
    so a lost chunk costs one grid, never a mix of two.
    """

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._parts: dict[int, Chunk] = {}
        self.incomplete = 0

    def add(self, payload: bytes) -> LeafGrid | None:
        ch = decode_chunk(payload)
        key = (ch.seq, ch.count, ch.cols, ch.rows)
        if key != self._key:
            if self._parts:
                self.incomplete += 1
            self._key, self._parts = key, {}
        self._parts[ch.index] = ch
        if len(self._parts) < ch.count:
            return None
        cells = np.full(ch.cols * ch.rows, UNKNOWN, np.uint8)
        for part in self._parts.values():
            cells[part.first:part.first + len(part.cells)] = np.frombuffer(part.cells, np.uint8)
        self._key, self._parts = None, {}
        return cells_to_grid(cells, ch.cols, ch.rows, seq=ch.seq)


def render_ascii(grid: LeafGrid) -> str:
    """A terminal picture: '#' mostly wood, '*' mostly leaf, '.' mostly free, '?' unknown."""
    lines = []
    for r in range(grid.shape[0]):
        row = []
        for c in range(grid.shape[1]):
            if not grid.known[r, c]:
                row.append("?")
                continue
            k = int(np.argmax([grid.wood[r, c], grid.leaf[r, c], grid.free[r, c]]))
            row.append("#*."[k])
        lines.append("".join(row))
    return "\n".join(lines)
