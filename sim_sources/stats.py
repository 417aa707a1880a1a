"""Class frequencies of generated recordings, overall and per species (``arborseg sim stats``)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from edge.classes import SIX
from edge.recording.codec import read_png

#: the paper's Table I (Digumarti et al., ICRA 2019): class frequencies over its dataset, %
PAPER_TABLE_I = {"ground": 35.2, "sky": 28.0, "trunk": 4.4, "branch": 7.9, "twig": 1.9, "leaf": 22.6}


def find_recordings(root: Path) -> list[Path]:
    root = Path(root)
    if (root / "meta.json").exists():
        return [root]
    return sorted(p.parent for p in root.glob("*/meta.json"))


def label_counts(rec: Path, every: int = 1) -> tuple[np.ndarray, int]:
    """Pixel counts per class id 0..255 over every ``every``-th frame of a recording, and the frames read."""
    counts = np.zeros(256, np.int64)
    n = 0
    lines = (rec / "frames.jsonl").read_text().splitlines()
    for i, line in enumerate(lines):
        if i % every or not line.strip():
            continue
        e = json.loads(line)
        if not e.get("labels"):
            continue
        counts += np.bincount(read_png(rec / e["labels"], "label8").ravel(), minlength=256)
        n += 1
    return counts, n


def dataset_stats(root: Path, every: int = 1) -> dict:
    recs = find_recordings(root)
    if not recs:
        raise ValueError(f"{root}: no recordings (no */meta.json) found")
    per_species: dict[str, dict] = {}
    total = np.zeros(256, np.int64)
    frames = 0
    for rec in recs:
        meta = json.loads((rec / "meta.json").read_text())
        sp = str(meta.get("species", rec.name))
        c, n = label_counts(rec, every)
        d = per_species.setdefault(sp, {"trees": 0, "frames": 0, "counts": np.zeros(256, np.int64)})
        d["trees"] += 1
        d["frames"] += n
        d["counts"] += c
        total += c
        frames += n

    def shares(c: np.ndarray) -> dict:
        s = c.sum()
        return {name: round(100.0 * float(c[i]) / s, 3) if s else 0.0 for i, name in enumerate(SIX.names)}

    return {
        "root": str(root),
        "recordings": len(recs),
        "frames": frames,
        "every": every,
        "class_percent": shares(total),
        "paper_table_i": PAPER_TABLE_I,
        "ratio_to_paper": {k: round(v / PAPER_TABLE_I[k], 3) for k, v in shares(total).items()},
        "species": {sp: {"trees": d["trees"], "frames": d["frames"], "frame_share_percent":
                         round(100.0 * d["frames"] / frames, 2) if frames else 0.0, "class_percent": shares(d["counts"])}
                    for sp, d in sorted(per_species.items())},
    }


def format_stats(s: dict) -> str:
    names = SIX.names
    head = f"{'':22s}" + "".join(f"{n:>8s}" for n in names)
    rows = [f"{s['recordings']} recordings, {s['frames']} frames read (every {s['every']}) under {s['root']}", "",
            "class frequencies, % of pixels", head]
    rows.append(f"{'all':22s}" + "".join(f"{s['class_percent'][n]:8.2f}" for n in names))
    rows.append(f"{'paper Table I':22s}" + "".join(f"{s['paper_table_i'][n]:8.2f}" for n in names))
    rows.append(f"{'ratio to paper':22s}" + "".join(f"{s['ratio_to_paper'][n]:8.2f}" for n in names))
    rows += ["", "per species", f"{'':22s}" + "".join(f"{n:>8s}" for n in names) + "   trees  frames  share"]
    for sp, d in s["species"].items():
        rows.append(f"{sp[:22]:22s}" + "".join(f"{d['class_percent'][n]:8.2f}" for n in names) +
                    f"  {d['trees']:6d}  {d['frames']:6d}  {d['frame_share_percent']:4.1f}%")
    return "\n".join(rows)
