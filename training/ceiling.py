"""How accurate can a network be whose class scores live on a coarser grid than the labels?

A segmentation net with output stride s (the edge model: 4) predicts one score vector per
s x s block and upsamples them bilinearly. Thin parts (twigs, leaf edges, gaps in the crown)
that cover less than a block are then hard to recover whatever the weights. The oracle here
gives such a net the best scores it could hope for, the area share of every class in each
block (the labels' own one-hot maps, area-averaged by s), upsamples them bilinearly as the
net does, and takes the argmax. Its accuracy estimates the ceiling that the output stride
and the image resolution put on a dataset's metrics: not a strict bound (sharper scores can
win a pixel here and there), but a yardstick for what a training run could still gain.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from edge.classes import SIX
from edge.progress import track
from edge.recording.codec import read_png

from .metrics import FOUR_NAMES, VOID, confusion, merge_to_four, summarize


def oracle_labels(gt: np.ndarray, stride: int, num_classes: int) -> np.ndarray:
    """Labels of the stride-``stride`` oracle for the label image ``gt`` (HxW, void = 255).

    Void pixels count for no class in the block shares; a block of only void takes its
    neighbours' scores through the bilinear upsampling.
    """
    if gt.ndim != 2:
        raise ValueError(f"labels: expected an HxW image, got shape {gt.shape}")
    if stride < 1:
        raise ValueError(f"stride: expected >= 1, got {stride}")
    if stride == 1:
        return gt.copy()
    h, w = gt.shape
    small = (-(-w // stride), -(-h // stride))  # ceil: the last partial block still gets scores
    best = np.full((h, w), -1.0, np.float32)
    out = np.zeros((h, w), np.uint8)
    for c in range(num_classes):
        share = cv2.resize((gt == c).astype(np.float32), small, interpolation=cv2.INTER_AREA)
        # align_corners=False bilinear, as the networks' F.interpolate
        score = cv2.resize(share, (w, h), interpolation=cv2.INTER_LINEAR)
        win = score > best
        best[win] = score[win]
        out[win] = c
    return out


def ceiling(labels, strides: list[int], num_classes: int = 6) -> dict[int, np.ndarray]:
    """6-class confusion matrices (gt rows, oracle columns) per stride over an iterable of label images."""
    cms = {s: np.zeros((num_classes, num_classes), np.int64) for s in strides}
    for gt in labels:
        for s in strides:
            cms[s] += confusion(gt, oracle_labels(gt, s, num_classes), num_classes)
    return cms


def report(cms: dict[int, np.ndarray], names: list[str] = SIX.names) -> dict:
    out = {}
    for s, cm in sorted(cms.items()):
        six = summarize(cm, list(names))
        four = summarize(merge_to_four(cm), FOUR_NAMES)
        out[str(s)] = {"six": six, "four": four}
    return out


def markdown(rep: dict, frames: int, root: str) -> str:
    names = [n for n in SIX.names if n not in ("ground", "sky")]
    rows = [f"Oracle at output stride s over {frames} labelled frames of {root}: recall per class, total accuracy "
            "of the tree classes (ground and sky excluded), mIoU of all six classes", "",
            "| stride | " + " | ".join(names) + " | total (6) | total (4) | mIoU (6) |",
            "|---|" + "---|" * (len(names) + 3)]
    for s, r in rep.items():
        rec = r["six"]["recall"]
        cells = [f"{rec[n]:.3f}" if rec[n] is not None else "-" for n in names]
        rows.append(f"| {s} | " + " | ".join(cells) + f" | {r['six']['total_accuracy_tree']:.3f} | "
                    f"{r['four']['total_accuracy_tree']:.3f} | {r['six']['miou']:.3f} |")
    return "\n".join(rows)


def label_images(refs, readers, every: int = 1, progress: bool = False):
    """The label images of ``refs`` (every ``every``-th), read without decoding RGB or depth."""
    for ref in track(refs[:: max(1, every)], label="ceiling", enabled=progress):
        reader = readers[ref.recording]
        path = Path(ref.recording) / reader.entries[ref.index]["labels"]
        gt = read_png(path, "label8")
        bad = (gt >= len(SIX.names)) & (gt != VOID)
        if bad.any():
            raise ValueError(f"{path}: label ids {sorted(set(np.unique(gt[bad]).tolist()))} are not six-class "
                             f"ids 0-{len(SIX.names) - 1} or void {VOID}")
        yield gt


def run(root: str, strides: list[int], split_name: str = "test", every: int = 1, progress: bool = False) -> dict:
    from .data import SplitConfig, index_frames, select_split

    refs, readers = index_frames(root)
    chosen = select_split(refs, split_name, SplitConfig())
    if not chosen:
        raise ValueError(f"{root}: the {split_name} split holds no labelled frames")
    cms = ceiling(label_images(chosen, readers, every, progress), strides)
    frames = len(chosen[:: max(1, every)])
    return {"root": str(root), "split": split_name, "frames": frames, "strides": report(cms),
            "confusion": {str(s): cm.tolist() for s, cm in cms.items()}}

