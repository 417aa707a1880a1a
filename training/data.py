"""Training data: recordings on disk -> frame references -> prepared numpy samples.

A dataset root is one recording (a folder with meta.json) or a folder of recordings (any
depth up to 3). Species and instance of a frame come from the frame's index entry, else
from the recording's meta.json (keys "species", "instance", also under "sim"), else the
recording's folder name. The paper's protocol holds out one instance per species for
testing (train on 4 trees of each species, test on the 5th).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from edge.classes import FOUR, SIX, six_to_four
from edge.recording import RecordingError, RecordingReader

from .augment import AugmentConfig, augment


@dataclass(frozen=True)
class FrameRef:
    recording: str
    index: int
    species: str
    instance: str


def find_recordings(root: str | Path, max_depth: int = 3) -> list[Path]:
    root = Path(root)
    if not root.exists():
        raise ValueError(f"data.root: {root} does not exist")
    if (root / "meta.json").is_file():
        return [root]
    found: list[Path] = []
    level = [root]
    for _ in range(max_depth):
        nxt = []
        for d in level:
            for c in sorted(p for p in d.iterdir() if p.is_dir()):
                (found if (c / "meta.json").is_file() else nxt).append(c)
        level = nxt
    if not found:
        raise ValueError(f"data.root: no recording (folder with meta.json) under {root}")
    return sorted(found)


def _lookup(d: dict, key: str):
    if key in d:
        return d[key]
    for nest in ("sim", "extra", "scene"):
        if isinstance(d.get(nest), dict) and key in d[nest]:
            return d[nest][key]
    return None


def index_frames(root: str | Path) -> tuple[list[FrameRef], dict[str, RecordingReader]]:
    refs: list[FrameRef] = []
    readers: dict[str, RecordingReader] = {}
    for rec in find_recordings(root):
        try:
            reader = RecordingReader(rec)
        except RecordingError as exc:
            raise ValueError(f"data.root: {exc}") from None
        readers[str(rec)] = reader
        m_species = _lookup(reader.meta, "species")
        m_instance = _lookup(reader.meta, "instance")
        for i, e in enumerate(reader.entries):
            if not e.get("labels"):
                continue  # a frame without ground truth cannot be trained or scored on
            species = e.get("species", m_species)
            instance = e.get("instance", m_instance)
            refs.append(FrameRef(str(rec), i, str(species if species is not None else rec.parent.name),
                                 str(instance if instance is not None else rec.name)))
    if not refs:
        raise ValueError(f"data.root: the recordings under {root} hold no labelled frames")
    return refs, readers


@dataclass
class SplitConfig:
    #: "last": hold out the last instance of every species (paper protocol); or a list of instance names
    test_instances: str | list = "last"
    #: train only on these species (None = all); the test set keeps every species
    train_species: list | None = None
    #: share of frames held out when a species has a single instance
    single_instance_test_share: float = 0.2
    #: keep every n-th frame (reduced scales)
    stride: int = 1
    #: at most this many frames per (species, instance) and split (0 = all)
    max_per_instance: int = 0
    #: the training set holds this many frames in all (0 = no such limit), spread evenly over the
    #: trained (species, instance) pairs and over each one's frames; instead of max_per_instance for
    #: training. The paper's species experiment keeps the training set's size fixed while the
    #: number of species varies, so fewer species means more views of each tree, not less data.
    train_frames_total: int = 0


def split(refs: list[FrameRef], cfg: SplitConfig) -> tuple[list[FrameRef], list[FrameRef]]:
    by_species: dict[str, dict[str, list[FrameRef]]] = {}
    for r in refs:
        by_species.setdefault(r.species, {}).setdefault(r.instance, []).append(r)
    train_sets: list[list[FrameRef]] = []
    test: list[FrameRef] = []
    for species, insts in sorted(by_species.items()):
        names = sorted(insts, key=_natural)
        if cfg.test_instances == "last":
            held = {names[-1]} if len(names) > 1 else set()
        else:
            held = {str(x) for x in cfg.test_instances}
        for inst in names:
            frames = insts[inst][:: max(1, cfg.stride)]
            if len(names) == 1 and cfg.test_instances == "last":
                n_test = max(1, int(math.ceil(len(frames) * cfg.single_instance_test_share)))
                tr, te = frames[:-n_test], frames[-n_test:]
            elif inst in held:
                tr, te = [], frames
            else:
                tr, te = frames, []
            if cfg.max_per_instance:
                te = spread(te, cfg.max_per_instance)
                if not cfg.train_frames_total:
                    tr = spread(tr, cfg.max_per_instance)
            if tr and (cfg.train_species is None or species in cfg.train_species):
                train_sets.append(tr)
            test += te
    if cfg.train_frames_total and train_sets:
        # the remainder goes to the first pairs, one frame each, so the total is exact where frames allow
        per, extra = divmod(cfg.train_frames_total, len(train_sets))
        train_sets = [spread(tr, per + (i < extra)) for i, tr in enumerate(train_sets)]
    return [r for tr in train_sets for r in tr], test


def select_split(refs: list[FrameRef], which: str, cfg: SplitConfig) -> list[FrameRef]:
    """The frames of split ``which``: test, train (``cfg``'s split) or all."""
    if which not in ("test", "train", "all"):
        raise ValueError(f"--split: expected test, train or all, got {which!r}")
    if which == "all":
        return refs
    tr, te = split(refs, cfg)
    return te if which == "test" else tr


def _natural(name: str):
    """Instance order: numbers numerically (2 before 10), other names alphabetically."""
    return (0, int(name), "") if name.isdigit() else (1, 0, name)


def spread(frames: list, n: int) -> list:
    """N of FRAMES evenly spaced over the list, in its order (all of them when there are no more than N):
    a subset of an index sorted by species and instance then holds every species and instance."""
    if len(frames) <= n:
        return frames
    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    return [frames[i] for i in idx]


@dataclass
class SampleConfig:
    width: int = 256
    height: int = 212
    num_classes: int = 6


@dataclass
class Sample:
    rgb: np.ndarray  # uint8 HxWx3
    depth: np.ndarray  # uint8 HxWxC (C may be 0)
    labels: np.ndarray  # uint8 HxW, VOID = 255
    ref: FrameRef | None = None
    info: dict = field(default_factory=dict)


def class_table(num_classes: int):
    if num_classes == 6:
        return SIX
    if num_classes == 4:
        return FOUR
    raise ValueError(f"data.num_classes: expected 6 or 4, got {num_classes}")


def prepare(frame, cfg: SampleConfig, encoder, noise, rng: np.random.Generator,
            aug: AugmentConfig | None = None) -> Sample:
    """Frame -> (noise) -> depth encoding at the frame's own resolution -> resize -> augment."""
    enc = encode_depth(frame, cfg, encoder, noise, rng)
    return finish(frame.rgb, frame.gt_labels, enc, cfg, rng, aug)


def encode_depth(frame, cfg: SampleConfig, encoder, noise, rng: np.random.Generator) -> np.ndarray:
    """The frame's depth encoding (after noise, when there is noise) at the sample size, uint8
    HxWxC. Without noise it draws nothing from ``rng`` and depends on the frame alone, so it
    can be cached (training.dataset.DepthCache)."""
    depth_m = frame.depth
    if noise is not None:
        depth_m = noise(depth_m, frame.intrinsics, rng)
    enc = (encoder(depth_m, frame.intrinsics, frame.gravity, frame.camera_height) if encoder is not None
           else np.zeros(depth_m.shape + (0,), np.uint8))
    if enc.ndim == 2:
        enc = enc[..., None]
    h, w = enc.shape[:2]
    if (w, h) != (cfg.width, cfg.height):
        if enc.shape[2]:
            enc = cv2.resize(enc, (cfg.width, cfg.height), interpolation=cv2.INTER_NEAREST).reshape(
                cfg.height, cfg.width, -1)
        else:
            enc = np.zeros((cfg.height, cfg.width, 0), np.uint8)
    return enc


def finish(rgb: np.ndarray, labels: np.ndarray, enc: np.ndarray, cfg: SampleConfig, rng: np.random.Generator,
           aug: AugmentConfig | None = None) -> Sample:
    """RGB and labels at the frame's resolution, ``enc`` at the sample size -> a sample:
    classes merged (4-class runs), RGB and labels resized, then augmented."""
    if cfg.num_classes == 4:
        labels = six_to_four(labels)
    h, w = labels.shape
    if (w, h) != (cfg.width, cfg.height):
        area = cv2.INTER_AREA if cfg.width < w else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (cfg.width, cfg.height), interpolation=area)
        labels = cv2.resize(labels, (cfg.width, cfg.height), interpolation=cv2.INTER_NEAREST)
    if aug is not None:
        if enc.shape[2] == 0:
            rgb, _, labels = augment(rgb, np.zeros(labels.shape + (1,), np.uint8), labels, aug, rng)
            enc = np.zeros(labels.shape + (0,), np.uint8)
        else:
            rgb, enc, labels = augment(rgb, enc, labels, aug, rng)
    return Sample(rgb, enc, labels)


def summarize_refs(refs: list[FrameRef]) -> dict:
    species: dict[str, set] = {}
    for r in refs:
        species.setdefault(r.species, set()).add(r.instance)
    return {"frames": len(refs), "species": {s: sorted(i) for s, i in sorted(species.items())}}
