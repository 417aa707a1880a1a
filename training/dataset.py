"""The torch side of the data: a Dataset over frame references, deterministic per epoch."""
from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from .augment import AugmentConfig
from .data import FrameRef, SampleConfig, prepare


class SegDataset(Dataset):
    """Sample i of epoch e is a pure function of (seed, e, i): augmentation and noise draw
    from ``np.random.default_rng([seed, e, i])``, so resuming replays the same samples."""

    def __init__(self, refs: list[FrameRef], readers: dict, cfg: SampleConfig, encoder, noise,
                 norm: dict, aug: AugmentConfig | None, seed: int) -> None:
        self.refs, self.readers, self.cfg = refs, readers, cfg
        self.encoder, self.noise, self.aug, self.seed = encoder, noise, aug, seed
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

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng([self.seed, self.epoch, i])
        s = prepare(self.load(i), self.cfg, self.encoder, self.noise, rng, self.aug)
        return to_tensors(s.rgb, s.depth, s.labels, self.rgb_mean, self.rgb_std, self.depth_mean,
                          self.depth_std) | {"index": i}


def to_tensors(rgb, depth, labels, rgb_mean, rgb_std, depth_mean, depth_std) -> dict:
    r = (rgb.astype(np.float32) / 255.0 - rgb_mean) / rgb_std
    d = (depth.astype(np.float32) / 255.0 - depth_mean) / depth_std
    return {"rgb": torch.from_numpy(np.ascontiguousarray(r.transpose(2, 0, 1))),
            "depth": torch.from_numpy(np.ascontiguousarray(d.transpose(2, 0, 1))),
            "labels": torch.from_numpy(labels.astype(np.int64))}
