"""The paper's experiments as run grids: table2, table3 and species (Fig. 5), and loso
(leave one species out: each species tested by a model trained on the other five, beside a
model trained on all six with the same number of frames).

Each grid is a list of run configs; every run is an ordinary training run in
OUT/runs/NAME (resumable: a finished run is not trained again), evaluated on its test
split. Results: OUT/results.json and OUT/results.md (the paper's layout).

Scales: smoke = seconds (tests); cpu = a few hours on 2 cores at 128x106 with a 1/4-width
SegNet and a frame subset; paper = the full protocol (256x212, full width, all frames,
more epochs) for a GPU machine.
"""
from __future__ import annotations

import itertools
import json
import random
import time
from pathlib import Path

from .config import merge_config
from .depth_encoding import CHANNELS

# (paper row name, arch, schedule)
TABLE2_ROWS = (("RGB", "rgb", "sync"), ("RGB-D", "rgbd_early", "sync"), ("RGB-HHA", "rgb_hha", "sync"),
               ("RGB-HA", "rgb_ha", "sync"), ("RGB-HHA-a", "rgb_hha", "async"), ("RGB-HA-a", "rgb_ha", "async"))
EDGE_ROW = ("Edge-Lite-a (ours)", "edge_lite", "async")
TABLE3_ROWS = (("RGB-HHA", "rgb_hha", "sync"), ("RGB-HHA-a", "rgb_hha", "async"))
#: leave-one-species-out: the paper's HHA net, asynchronous, on the six classes the edge model predicts
LOSO_NET = ("rgb_hha", 6)
EXPERIMENTS = ("table2", "table3", "species", "loso")

SCALES = {
    "smoke": {"data": {"width": 48, "height": 40}, "model": {"width_mult": 0.125},
              "split": {"max_per_instance": 2},
              "schedule": {"epochs": 1, "epochs_rgb": 1, "epochs_depth": 1, "epochs_fused": 1, "batch_size": 2,
                           "max_steps_per_epoch": 2, "val_frames": 4},
              "species_k": (1, 2), "combos": 1, "species_train_frames": 3},
    "cpu": {"data": {"width": 128, "height": 106}, "model": {"width_mult": 0.25},
            "split": {"max_per_instance": 24},
            "schedule": {"epochs": 6, "epochs_rgb": 4, "epochs_depth": 4, "epochs_fused": 2, "batch_size": 4,
                         "lr": 0.02, "lr_rest": 0.02, "lr_rgb_encoder": 0.002, "lr_depth": 0.0002, "val_frames": 60},
            "species_k": (1, 2, 3, 4, 5), "combos": 3, "species_train_frames": 240},
    "paper": {"data": {"width": 256, "height": 212}, "model": {"width_mult": 1.0},
              "split": {},
              "schedule": {"epochs": 40, "epochs_rgb": 30, "epochs_depth": 30, "epochs_fused": 10, "batch_size": 8,
                           "num_workers": 4},
              "species_k": (1, 2, 3, 4, 5), "combos": 3, "species_train_frames": 5760},
}


def _run_cfg(name: str, arch: str, mode: str, classes: int, weighting: str, scale: dict, data: str, out: Path,
             seed: int, over: dict | None = None) -> dict:
    enc = {"rgb": "", "rgbd_early": "inverse_depth", "rgb_ha": "ha", "rgb_hha": "hha", "edge_lite": "hha"}[arch]
    d = {"run": {"name": name, "out": str(out / "runs"), "seed": seed},
         "data": {"root": data, "num_classes": classes, "depth_encoding": enc},
         "model": {"arch": arch}, "schedule": {"mode": mode, "weighting": weighting}}
    d = merge_config(d, {k: v for k, v in scale.items() if k in ("data", "model", "split", "schedule")})
    return merge_config(d, over or {})


def grid(name: str, scale_name: str, data: str, out: Path, seed: int = 0, species: list[str] | None = None,
         noise: str = "kinect") -> list[dict]:
    """The run configs of an experiment (each with an extra '_key' describing its cell)."""
    if name not in EXPERIMENTS:
        raise ValueError(f"experiment: unknown {name!r}; choose {', '.join(EXPERIMENTS)}")
    if scale_name not in SCALES:
        raise ValueError(f"--scale: unknown {scale_name!r}; choose one of {', '.join(SCALES)}")
    scale = SCALES[scale_name]
    runs = []

    def add(cfg: dict, key: dict) -> None:
        cfg["_key"] = key
        runs.append(cfg)

    if name in ("table2", "table3"):
        rows = TABLE2_ROWS + (EDGE_ROW,) if name == "table2" else TABLE3_ROWS
        for (row, arch, mode), classes, weighting in itertools.product(rows, (6, 4), ("median_frequency", "none")):
            rn = f"{name}-{arch}-{mode}-c{classes}-{'w' if weighting != 'none' else 'nw'}"
            over = {"data": {"noise": noise, "eval_noise": noise}} if name == "table3" else {}
            add(_run_cfg(rn, arch, mode, classes, weighting, scale, data, out, seed, over),
                {"row": row, "classes": classes, "weighted": weighting != "none"})
        return runs
    if not species:
        raise ValueError(f"experiment {name}: the dataset names no species")
    if name == "loso":
        if len(species) < 3:
            raise ValueError(f"experiment loso: the dataset holds {len(species)} species; it needs at least 3")
        arch, classes = LOSO_NET
        for left_out in [None] + list(species):
            trained = [x for x in species if x != left_out]
            rn = f"loso-{arch}-c{classes}-" + ("all" if left_out is None else f"without-{left_out}")
            add(_run_cfg(rn, arch, "async", classes, "none", scale, data, out, seed,
                         {"split": {"train_species": trained, "train_frames_total": scale["species_train_frames"]}}),
                {"arch": arch, "classes": classes, "left_out": left_out})
        return runs
    rng = random.Random(seed)
    # the paper's two best: RGB-HHA-a for 4 classes, RGB-HA-a for 6 classes
    for arch, classes in (("rgb_hha", 4), ("rgb_ha", 6)):
        for k in scale["species_k"]:
            if k >= len(species):
                continue
            combos = set()
            tries = 0
            while len(combos) < scale["combos"] and tries < 100:
                combos.add(tuple(sorted(rng.sample(species, k))))
                tries += 1
            for j, combo in enumerate(sorted(combos)):
                rn = f"species-{arch}-c{classes}-k{k}-{j}"
                # the same number of training frames for every k, as in the paper (5760 there)
                add(_run_cfg(rn, arch, "async", classes, "none", scale, data, out, seed,
                             {"split": {"train_species": list(combo),
                                        "train_frames_total": scale["species_train_frames"]}}),
                    {"arch": arch, "classes": classes, "k": k, "combo": list(combo)})
    return runs


def run_experiment(name: str, scale_name: str, data: str, out: str | Path, seed: int = 0,
                   noise: str = "kinect", progress: bool = True,
                   only: int = 0, match: str | None = None, finished_only: bool = False) -> dict:
    """Train (unless finished_only) and evaluate every cell; OUT/results.json and .md are
    rewritten after each cell. finished_only: report the cells already trained, train none
    (a look at a grid that another process is still running, or one stopped half way)."""
    from .config import from_dict
    from .data import index_frames
    from .evaluate import evaluate
    from .train import Trainer

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    refs, _ = index_frames(data)
    species = sorted({r.species for r in refs})
    runs = grid(name, scale_name, data, out, seed, species, noise)
    if match:
        import re

        runs = [r for r in runs if re.search(match, r["run"]["name"])]
    if only:
        runs = runs[:only]
    if not runs:
        raise ValueError(f"--match: no cell of {name} matches {match!r}")
    results: list[dict] = []
    skipped: list[str] = []
    t0 = time.monotonic()
    for i, rc in enumerate(runs, 1):
        key = rc.pop("_key")
        cfg = from_dict(rc, f"experiment {name} run {rc['run']['name']}")
        run_dir = Path(cfg.run.out) / cfg.run.name
        trained = (run_dir / "model.pt").exists()
        if finished_only and not trained:
            skipped.append(cfg.run.name)
            continue
        if progress:
            print(f"[{i}/{len(runs)}] {cfg.run.name}  ({time.monotonic() - t0:.0f} s so far)", flush=True)
        if not trained:
            Trainer(cfg, run_dir, progress=progress).run()
        rep = _evaluate_once(run_dir, evaluate)
        results.append({"key": key, "run": cfg.run.name, "metrics": {
            k: rep[k] for k in ("recall", "iou", "miou", "total_accuracy_tree", "pixel_accuracy", "images")},
            "groups": {g: {k: s[k] for k in ("total_accuracy_tree", "miou", "merged_4class_total") if k in s}
                       for g, s in rep["groups"].items()}})
        # rewritten after every cell, so a long grid that is stopped still leaves its finished cells
        body = {"experiment": name, "scale": scale_name, "match": match, "scale_settings": SCALES[scale_name],
                "data": str(data), "seconds": round(time.monotonic() - t0, 1),
                "cells_done": len(results), "cells": len(runs), "runs": results}
        _write(out, body)
    if finished_only:
        if not results:
            raise ValueError(f"--finished-only: none of the {len(runs)} cells of {name} in {out} is trained yet")
        body["not_trained"] = skipped
        _write(out, body)
    return body


def _evaluate_once(run_dir: Path, evaluate) -> dict:
    """The test-split report of a cell, computed once per trained model: a grid that is resumed
    or reported again (--finished-only) re-reads it instead of re-running the test split. The
    cache names the model file's size and mtime; a retrained model is evaluated afresh."""
    model = (run_dir / "model.pt").stat()
    stamp = {"model_size": model.st_size, "model_mtime_ns": model.st_mtime_ns}
    cache = run_dir / "experiment-eval.json"
    if cache.exists():
        try:
            got = json.loads(cache.read_text())
            if got.get("stamp") == stamp:
                return got["report"]
        except (ValueError, KeyError):
            pass  # unreadable: evaluate again and rewrite it
    from .train import _atomic_json

    rep = evaluate(run_dir)
    _atomic_json(cache, {"stamp": stamp, "report": rep})
    return rep


def _write(out: Path, body: dict) -> None:
    (out / "results.json").write_text(json.dumps(body, indent=1))
    (out / "results.md").write_text(markdown(body))


def _f(v) -> str:
    return "–" if v is None else f"{v:.3f}"


def markdown(body: dict) -> str:
    name = body["experiment"]
    head = [f"### {name} (scale {body['scale']}, data {body['data']})", ""]
    if body.get("not_trained"):
        head += [f"{body['cells_done']} of {body['cells']} cells trained so far; not yet: "
                 + ", ".join(f"`{n}`" for n in body["not_trained"]), ""]
    if name in ("table2", "table3"):
        rows = []
        for classes, cols in ((6, ("trunk", "branch", "twig", "leaf")), (4, ("wood", "leaf"))):
            if not any(r["key"]["classes"] == classes for r in body["runs"]):
                continue
            w = " | ".join(f"{c} (w)" for c in cols)
            nw = " | ".join(f"{c} (nw)" for c in cols)
            rows += [f"**{classes} classes** (w = median-frequency weighted loss, nw = non-weighted)", "",
                     f"| network | {w} | total (w) | {nw} | total (nw) |",
                     "|---|" + "---|" * (2 * len(cols) + 2)]
            order = []
            for r in body["runs"]:
                if r["key"]["classes"] == classes and r["key"]["row"] not in order:
                    order.append(r["key"]["row"])
            for row in order:
                cells = []
                for weighted in (True, False):
                    m = next((r["metrics"] for r in body["runs"] if r["key"]["row"] == row
                              and r["key"]["classes"] == classes and r["key"]["weighted"] == weighted), None)
                    if m is None:
                        cells += ["–"] * (len(cols) + 1)
                    else:
                        cells += [_f(m["recall"].get(c)) for c in cols] + [_f(m["total_accuracy_tree"])]
                rows.append(f"| {row} | " + " | ".join(cells) + " |")
            rows.append("")
        return "\n".join(head + ["Class accuracy (recall); total excludes ground and sky.", ""] + rows)
    if name == "loso":
        return "\n".join(head + loso_rows(body["runs"]))
    rows = ["| network | classes | k species | in-species acc (mean ± std) | out-of-species acc (mean ± std) | runs |",
            "|---|---|---|---|---|---|"]
    import numpy as np

    cells: dict = {}
    for r in body["runs"]:
        k = r["key"]
        for g in ("in_species", "out_of_species"):
            v = r["groups"].get(g, {}).get("total_accuracy_tree")
            if v is not None:
                cells.setdefault((k["arch"], k["classes"], k["k"]), {}).setdefault(g, []).append(v)
    for (arch, classes, k), d in sorted(cells.items()):
        ms = [f"{np.mean(d[g]):.3f} ± {np.std(d[g]):.3f}" if d.get(g) else "–" for g in ("in_species", "out_of_species")]
        rows.append(f"| {arch}-a | {classes} | {k} | {ms[0]} | {ms[1]} | {len(d.get('in_species', []))} |")
    return "\n".join(head + rows)


def loso_rows(runs: list[dict]) -> list[str]:
    """Per species: its total accuracy when trained on (the all-species model, and the mean over the
    leave-one-out models that keep it: five species and the same frames, like the model that leaves
    it out) and when left out, 6 classes and 4 (read off the 6); the gap left out minus kept; the
    mean over the species whose cells are all trained."""
    import numpy as np

    def total(run, sp, key):
        return (run["groups"].get(f"species:{sp}") or {}).get(key) if run else None

    every = next((r for r in runs if r["key"]["left_out"] is None), None)
    left = {r["key"]["left_out"]: r for r in runs if r["key"]["left_out"] is not None}
    rows = ["Total accuracy over the tree classes on each species' test trees (6 classes; 4 classes in brackets, "
            "read off the same predictions).", "",
            "| species | trained on all six | trained on: mean of the five-species models that keep it | left out | "
            "left out minus kept (points) |", "|---|---|---|---|---|"]
    fmt = lambda a, b: "–" if a is None else f"{a:.3f} ({b:.3f})" if b is not None else f"{a:.3f}"  # noqa: E731

    def gap(kept6, kept4, left6, left4):
        if kept6 is None or left6 is None:
            return "–"
        return f"{100 * (left6 - kept6):+.1f}" + (f" ({100 * (left4 - kept4):+.1f})" if None not in (kept4, left4) else "")

    means: dict[str, list[float]] = {}
    for sp in sorted(left):
        cells = []
        for key in ("total_accuracy_tree", "merged_4class_total"):
            kept = [v for v in (total(r, sp, key) for s2, r in left.items() if s2 != sp) if v is not None]
            cells.append((total(every, sp, key), float(np.mean(kept)) if kept else None, total(left[sp], sp, key)))
        (a6, k6, l6), (a4, k4, l4) = cells
        rows.append(f"| {sp} | {fmt(a6, a4)} | {fmt(k6, k4)} | {fmt(l6, l4)} | {gap(k6, k4, l6, l4)} |")
        if k6 is not None and l6 is not None:
            for name, v in (("all6", a6), ("all4", a4), ("kept6", k6), ("kept4", k4), ("left6", l6), ("left4", l4)):
                if v is not None:
                    means.setdefault(name, []).append(v)
    if means.get("left6"):
        m = {k: float(np.mean(v)) for k, v in means.items()}
        rows.append(f"| **mean of {len(means['left6'])}** | {fmt(m.get('all6'), m.get('all4'))} | "
                    f"{fmt(m['kept6'], m.get('kept4'))} | {fmt(m['left6'], m.get('left4'))} | "
                    f"{gap(m['kept6'], m.get('kept4'), m['left6'], m.get('left4'))} |")
    return rows


__all__ = ["SCALES", "EXPERIMENTS", "grid", "run_experiment", "markdown", "loso_rows", "CHANNELS"]
