"""Segmentation metrics on numpy arrays: confusion matrices and what is read off them.

Void (255) pixels are ignored everywhere. A class with no ground-truth pixels has no
recall (None in reports, skipped in means) instead of a 0 that would drag means down.
"""
from __future__ import annotations

import numpy as np

VOID = 255
#: GT half-width strata (pixels) for the thin-structure recall
THICKNESS_BINS = ((0.0, 2.0), (2.0, 4.0), (4.0, 8.0), (8.0, float("inf")))


def confusion(gt: np.ndarray, pred: np.ndarray, num_classes: int) -> np.ndarray:
    """K x K int64 matrix, rows = ground truth, columns = prediction; void gt is skipped."""
    if gt.shape != pred.shape:
        raise ValueError(f"pred: expected shape {gt.shape} like the labels, got {pred.shape}")
    g = gt.reshape(-1).astype(np.int64)
    p = pred.reshape(-1).astype(np.int64)
    keep = (g != VOID) & (g < num_classes)
    bad = keep & ((p < 0) | (p >= num_classes))
    if bad.any():
        raise ValueError(f"pred: class ids must be < {num_classes}, got {int(p[bad].max())}")
    return np.bincount(g[keep] * num_classes + p[keep], minlength=num_classes**2).reshape(num_classes, num_classes)


def _safe_div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.full(a.shape, np.nan)
    np.divide(a, b, out=out, where=b > 0)
    return out


def recall(cm: np.ndarray) -> np.ndarray:
    """Per-class accuracy in the paper's sense (diag / GT row sum); NaN where the class is absent."""
    return _safe_div(np.diag(cm).astype(float), cm.sum(1).astype(float))


def iou(cm: np.ndarray) -> np.ndarray:
    tp = np.diag(cm).astype(float)
    return _safe_div(tp, cm.sum(0) + cm.sum(1) - tp)


def total_accuracy(cm: np.ndarray, classes: list[int] | None = None) -> float:
    """Correct / all GT pixels of ``classes`` (the paper's 'total' uses the tree classes only)."""
    idx = np.arange(cm.shape[0]) if classes is None else np.asarray(classes)
    n = cm[idx].sum()
    return float(cm[idx, idx].sum() / n) if n else float("nan")


def nanmean(a) -> float:
    a = np.asarray(a, float)
    a = a[~np.isnan(a)]
    return float(a.mean()) if a.size else float("nan")


SIX_NAMES = ["ground", "sky", "trunk", "branch", "twig", "leaf"]
FOUR_NAMES = ["ground", "sky", "wood", "leaf"]
_SIX_TO_FOUR = np.array([0, 1, 2, 2, 2, 3])


def merge_to_four(cm6: np.ndarray) -> np.ndarray:
    """Collapse a 6-class confusion matrix (gt rows, pred columns) into ground, sky, wood, leaf."""
    m = np.zeros((4, 4), cm6.dtype)
    np.add.at(m, (_SIX_TO_FOUR[:, None].repeat(6, 1), _SIX_TO_FOUR[None, :].repeat(6, 0)), cm6)
    return m


def tree_class_ids(names: list[str]) -> list[int]:
    return [i for i, n in enumerate(names) if n not in ("ground", "sky")]


def summarize(cm: np.ndarray, names: list[str]) -> dict:
    rec, ious = recall(cm), iou(cm)
    tree = tree_class_ids(names)
    clean = lambda v: None if np.isnan(v) else float(v)  # noqa: E731
    return {
        "recall": {n: clean(v) for n, v in zip(names, rec)},
        "iou": {n: clean(v) for n, v in zip(names, ious)},
        "miou": clean(nanmean(ious)),
        "miou_tree": clean(nanmean(ious[tree])),
        "total_accuracy_tree": clean(total_accuracy(cm, tree)),
        "pixel_accuracy": clean(total_accuracy(cm)),
        "class_mean_accuracy": clean(nanmean(rec)),
        "pixels": int(cm.sum()),
    }


# -- boundaries ----------------------------------------------------------------------
def boundary(mask: np.ndarray) -> np.ndarray:
    """Pixels of ``mask`` with a 4-neighbour outside it (the image border does not count)."""
    m = mask.astype(bool)
    p = np.pad(m, 1, mode="edge")
    inner = p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    return m & ~inner


def _distance_to(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance of every pixel to the nearest True pixel of ``mask`` (inf if none)."""
    import cv2

    if not mask.any():
        return np.full(mask.shape, np.inf, np.float32)
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def boundary_f1(gt: np.ndarray, pred: np.ndarray, cls: int, tol_px: float) -> float | None:
    """Boundary F1 (Csurka et al. 2013) of one class in one image; None if the class is in neither.

    Void pixels are excluded: boundaries are taken of the masks restricted to labelled pixels.
    """
    valid = gt != VOID
    bg = boundary((gt == cls) & valid)
    bp = boundary((pred == cls) & valid)
    if not bg.any() and not bp.any():
        return None
    if not bg.any() or not bp.any():
        return 0.0
    precision = float((_distance_to(bg)[bp] <= tol_px).mean())
    rec = float((_distance_to(bp)[bg] <= tol_px).mean())
    return 0.0 if precision + rec == 0 else 2 * precision * rec / (precision + rec)


def half_width(mask: np.ndarray) -> np.ndarray:
    """Local half-width of a structure at each of its pixels.

    The distance transform gives each pixel its distance to the background; the structure's
    half-width at a pixel is the largest such distance nearby (the medial-axis value), taken
    as a grey dilation over a window as wide as the largest half-width in the mask. Thinness
    from the distance transform, not from a morphological opening (which deletes thin parts).
    """
    import cv2

    m = mask.astype(np.uint8)
    if not m.any():
        return np.zeros(mask.shape, np.float32)
    dt = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    r = int(np.ceil(min(dt.max(), 16)))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return np.where(m > 0, cv2.dilate(dt, k), 0).astype(np.float32)


def thickness_counts(gt: np.ndarray, pred: np.ndarray, cls: int) -> np.ndarray:
    """[bins, 2] counts: (GT pixels of ``cls`` in each half-width bin, of those predicted ``cls``)."""
    m = gt == cls
    hw = half_width(m)
    out = np.zeros((len(THICKNESS_BINS), 2), np.int64)
    for i, (lo, hi) in enumerate(THICKNESS_BINS):
        sel = m & (hw > lo if lo > 0 else True) & (hw <= hi)
        out[i] = sel.sum(), (sel & (pred == cls)).sum()
    return out


class Evaluator:
    """Accumulates confusion matrices (overall and per group), boundary F1 and thin recall."""

    def __init__(self, names: list[str], boundary_tol_px: float = 2.0, thin_class: str | None = "twig") -> None:
        self.names = list(names)
        self.k = len(names)
        self.cm = np.zeros((self.k, self.k), np.int64)
        self.groups: dict[str, np.ndarray] = {}
        self.tol = boundary_tol_px
        self.bf1: list[list[float]] = [[] for _ in range(self.k)]
        self.thin = self.names.index(thin_class) if thin_class in self.names else None
        self.thin_counts = np.zeros((len(THICKNESS_BINS), 2), np.int64)
        self.images = 0

    def add(self, gt: np.ndarray, pred: np.ndarray, group: str | tuple[str, ...] | list[str] | None = None) -> None:
        """``group``: the name, or names, of the groups the frame also counts in (its species, whether
        that species was trained on); the overall figures count it once."""
        cm = confusion(gt, pred, self.k)
        self.cm += cm
        for g in ([group] if isinstance(group, str) else group or ()):
            self.groups[g] = self.groups.get(g, np.zeros_like(cm)) + cm
        for c in range(self.k):
            f = boundary_f1(gt, pred, c, self.tol)
            if f is not None:
                self.bf1[c].append(f)
        if self.thin is not None:
            self.thin_counts += thickness_counts(gt, pred, self.thin)
        self.images += 1

    def report(self) -> dict:
        out = summarize(self.cm, self.names)
        out["images"] = self.images
        out["boundary_f1"] = {n: (float(np.mean(v)) if v else None) for n, v in zip(self.names, self.bf1)}
        out["boundary_tolerance_px"] = self.tol
        if self.thin is not None:
            out["thin_recall"] = {
                "class": self.names[self.thin],
                "bins_px": [[lo, None if hi == float("inf") else hi] for lo, hi in THICKNESS_BINS],
                "gt_pixels": self.thin_counts[:, 0].tolist(),
                "recall": [float(h / n) if n else None for n, h in self.thin_counts],
            }
        six = list(self.names) == SIX_NAMES
        out["groups"] = {}
        for g, cm in sorted(self.groups.items()):
            out["groups"][g] = summarize(cm, self.names)
            if six:
                out["groups"][g]["merged_4class_total"] = summarize(merge_to_four(cm), FOUR_NAMES)["total_accuracy_tree"]
        out["confusion"] = self.cm.tolist()
        if six:
            # The paper's 4-class case, read off the 6-class predictions: trunk, branch, twig -> wood.
            out["merged_4class"] = summarize(merge_to_four(self.cm), FOUR_NAMES)
        return out
