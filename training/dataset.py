"""The torch side of the data: a Dataset over frame references, deterministic per epoch, and
the cache of clean depth encodings."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from edge.atomic import atomic_write

from .augment import AugmentConfig
from .data import FrameRef, SampleConfig, encode_depth, finish, prepare


class SegDataset(Dataset):
    """Sample i of epoch e is a pure function of (seed, e, i): augmentation and noise draw
    from ``np.random.default_rng([seed, e, i])``, so resuming replays the same samples.

    With a ``cache`` and no depth noise, the depth encoding of a frame (the costly HHA) is
    computed once and read back afterwards; the samples are bit-identical either way."""

    def __init__(self, refs: list[FrameRef], readers: dict, cfg: SampleConfig, encoder, noise,
                 norm: dict, aug: AugmentConfig | None, seed: int, cache: DepthCache | None = None) -> None:
        self.refs, self.readers, self.cfg = refs, readers, cfg
        self.encoder, self.noise, self.aug, self.seed = encoder, noise, aug, seed
        # noise is drawn per sample and epoch, so a noisy encoding is never the same twice
        self.cache = cache if noise is None and encoder is not None else None
        self.rgb_mean = np.asarray(norm["rgb_mean"], np.float32)
        self.rgb_std = np.asarray(norm["rgb_std"], np.float32)
        self.depth_mean = float(norm["depth_mean"])
        self.depth_std = float(norm["depth_std"])
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.refs)

    def load(self, i: int):
        ref = self.refs[i]
        return self.readers[ref.recording].load(ref.index).frame

    def sample(self, i: int, rng: np.random.Generator):
        if self.cache is None:
            return prepare(self.load(i), self.cfg, self.encoder, self.noise, rng, self.aug)
        ref = self.refs[i]
        enc = self.cache.get(ref)
        if enc is None:
            frame = self.load(i)
            enc = encode_depth(frame, self.cfg, self.encoder, None, rng)
            self.cache.put(ref, enc)
            return finish(frame.rgb, frame.gt_labels, enc, self.cfg, rng, self.aug)
        rgb, labels = self.cache.rgb_labels(ref)
        return finish(rgb, labels, enc, self.cfg, rng, self.aug)

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng([self.seed, self.epoch, i])
        s = self.sample(i, rng)
        return to_tensors(s.rgb, s.depth, s.labels, self.rgb_mean, self.rgb_std, self.depth_mean,
                          self.depth_std) | {"index": i}


def to_tensors(rgb, depth, labels, rgb_mean, rgb_std, depth_mean, depth_std) -> dict:
    r = (rgb.astype(np.float32) / 255.0 - rgb_mean) / rgb_std
    d = (depth.astype(np.float32) / 255.0 - depth_mean) / depth_std
    return {"rgb": torch.from_numpy(np.ascontiguousarray(r.transpose(2, 0, 1))),
            "depth": torch.from_numpy(np.ascontiguousarray(d.transpose(2, 0, 1))),
            "labels": torch.from_numpy(labels.astype(np.int64))}


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def encoder_code_digest() -> str:
    """A digest of the depth-encoding code (the edge.depth package): a change to the HHA
    invalidates what was cached with the old one."""
    import edge.depth

    pkg = Path(edge.depth.__file__).parent
    h = hashlib.sha256()
    for f in sorted(pkg.glob("*.py")):
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


class DepthCache:
    """Clean depth encodings (uint8 HxWxC at the sample size, one .npy per frame) under ROOT.

    A recording's folder is named by a digest of everything the encoding depends on: the
    encoding and its ranges, the sample size, the recording's resolved path, its meta.json
    (intrinsics) and frames.jsonl (gravity, camera height), and the depth-encoding code. A
    frame's file name carries the size and modification time of its depth PNG. A change to
    any of them reads as a miss, never as a stale encoding; ROOT can be deleted at any time.
    Files are written to a temporary name and renamed, so readers (DataLoader workers, DDP
    ranks) see a whole file or none."""

    def __init__(self, root: str | Path, readers: dict, encoding: str, ranges: dict | None,
                 size: tuple[int, int]) -> None:
        self.root = Path(root).expanduser()
        self.readers = readers
        code = encoder_code_digest()
        self.dirs: dict[str, Path] = {}
        for rec, reader in readers.items():
            key = {"encoding": encoding, "ranges": ranges, "size": list(size),
                   "recording": str(Path(rec).resolve()),
                   "meta_sha256": _sha((reader.path / "meta.json").read_bytes()),
                   "index_sha256": _sha((reader.path / "frames.jsonl").read_bytes()), "code_sha256": code}
            digest = _sha(json.dumps(key, sort_keys=True).encode())[:24]
            d = self.root / f"{Path(rec).name}-{digest}"
            try:
                d.mkdir(parents=True, exist_ok=True)
                if not (d / "key.json").exists():
                    atomic_write(d / "key.json", json.dumps(key, indent=1), unique=True)
            except OSError as exc:
                raise ValueError(f"data.cache: cannot keep the cache in {self.root}: {exc.strerror or exc} ({d})") from None
            self.dirs[rec] = d
        self.hits = self.misses = 0

    def path(self, ref: FrameRef) -> Path:
        reader = self.readers[ref.recording]
        st = (reader.path / reader.entries[ref.index]["depth"]).stat()
        return self.dirs[ref.recording] / f"{ref.index:06d}-{st.st_size}-{st.st_mtime_ns}.npy"

    def get(self, ref: FrameRef) -> np.ndarray | None:
        try:
            enc = np.load(self.path(ref), allow_pickle=False)
        except (OSError, ValueError, EOFError):  # not cached yet, or a foreign file: encode again
            self.misses += 1
            return None
        self.hits += 1
        return enc

    def put(self, ref: FrameRef, enc: np.ndarray) -> None:
        import io

        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(enc), allow_pickle=False)
        atomic_write(self.path(ref), buf.getvalue(), unique=True)

    def rgb_labels(self, ref: FrameRef) -> tuple[np.ndarray, np.ndarray]:
        """The frame's RGB and ground-truth labels, without decoding its depth (or anything else)."""
        from edge.recording.codec import read_png

        reader = self.readers[ref.recording]
        e = reader.entries[ref.index]
        return read_png(reader.path / e["rgb"], "rgb"), read_png(reader.path / e["labels"], "label8")
