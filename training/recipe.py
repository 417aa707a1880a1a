"""The shipped model's training recipe as one resumable command (`arborseg train recipe`).

Six runs, each started from the one before (docs/results.md, "How the shipped model is trained"):

1. ``stride4``: the late-fusion network at output stride 4 (2 x EfficientNet-Lite0, the RGB one
   from ImageNet weights), the paper's asynchronous schedule: RGB net, depth net, then fused;
2. ``fine``: the fused phase again with the full-resolution head, from step 1's model, the RGB
   and depth phases taken over from step 1 as they are;
3. ``fast``: the fast edge model (RGB branch on the half-size image, depth branch on the
   quarter-size HHA, 1x1 fusion), every layer fine-tuned jointly from step 2's model;
4. ``head``: the narrower full-resolution head trained alone on step 3's model, from the labels
   and step 3's predictions;
5. ``joint``: every layer of step 4's model fine-tuned jointly, still learning step 3's predictions;
6. ``long``: every layer of step 5's model fine-tuned again for eight epochs, from the labels alone.

With ``without``, every step trains on the other species only (leave one species out): the
recipe's model that has never seen that species. A finished step (its model.pt) is skipped; a
stopped one continues from its checkpoints, so the command can be run again until it is done.
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path

CONFIGS = Path(__file__).resolve().parent / "configs"
STEPS = ("stride4", "fine", "fast", "head", "joint", "long")
#: the step whose model the recipe ends with
LAST = STEPS[-1]

#: overrides of every step at each scale ("shipped": as the shipped model was trained)
SCALES = {
    "shipped": {},
    "smoke": {"data": {"width": 48, "height": 40},
              "schedule": {"batch_size": 2, "max_steps_per_epoch": 2, "val_frames": 2,
                           "epochs": 1, "epochs_rgb": 1, "epochs_depth": 1, "epochs_fused": 1}},
}


def step_configs(data: str, out: Path, species: list[str], without: str | None = None,
                 scale: str = "shipped", threads: int = 0, seed: int = 0, cache: str = "",
                 workers: int = 0) -> list[tuple[str, dict]]:
    """(step, config dict) of the runs, in order; each names the model.pt it starts from."""
    from .config import load, merge_config

    if scale not in SCALES:
        raise ValueError(f"--scale: unknown {scale!r} for the recipe; choose one of {', '.join(SCALES)}")
    if without is not None and without not in species:
        raise ValueError(f"--without: {without!r} is not a species of {data} ({', '.join(species)})")
    suffix = f"-without-{without}" if without else ""
    runs = out / "runs"
    name = {s: f"recipe-{s}{suffix}" for s in STEPS}
    common = {"run": {"out": str(runs), "seed": seed, "threads": threads}, "data": {"root": data, "cache": cache},
              "schedule": {"num_workers": workers}}
    if without:
        common["split"] = {"train_species": [s for s in species if s != without]}
    model = {s: str(runs / name[s] / "model.pt") for s in STEPS}
    async_phases = {"schedule": {"weighting": "none", "val_frames": 120, "epochs_rgb": 3, "epochs_depth": 2}}
    steps = {
        "stride4": ("edge_lite_async.toml", merge_config(async_phases, {"schedule": {"epochs_fused": 5,
                                                                               "lr_drop_epoch": 3}})),
        "fine": ("edge_lite_async.toml", merge_config(async_phases, {
            "model": {"fine_head": True, "init_from": model["stride4"]},
            "schedule": {"epochs_fused": 3, "lr_drop_epoch": 2}})),
        "fast": ("edge_fast.toml", {"model": {"init_from": model["fine"]}}),
        "head": ("edge_fast_head.toml", {"model": {"init_from": model["fast"]},
                                         "schedule": {"distill_from": model["fast"]}}),
        "joint": ("edge_fast_head.toml", {"model": {"init_from": model["head"]},
                                          "schedule": {"distill_from": model["fast"], "trainable": "all",
                                                       "freeze_bn": True, "lr": 0.002, "epochs": 2,
                                                       "lr_drop_epoch": 1}}),
        "long": ("edge_fast_head.toml", {"model": {"init_from": model["joint"]},
                                         "schedule": {"trainable": "all", "freeze_bn": True, "lr": 0.002,
                                                      "epochs": 8, "lr_drop_epoch": 0}}),
    }
    out_cfgs = []
    for s in STEPS:
        file, over = steps[s]
        base = load(CONFIGS / file).to_dict()
        cfg = merge_config(merge_config(base, common), over)
        cfg["run"] = {**cfg["run"], "name": name[s]}
        if scale != "shipped":  # the scale's limits win over the step's own settings
            cfg = merge_config(cfg, SCALES[scale])
        out_cfgs.append((s, cfg))
    return out_cfgs


def _carry_branch_phases(src: Path, dst: Path) -> None:
    """Step 2 trains only the fused phase: step 1's finished RGB and depth phases are its own."""
    (dst / "checkpoints").mkdir(parents=True, exist_ok=True)
    for phase in ("rgb", "depth"):
        for kind in ("final", "last"):
            f = src / "checkpoints" / f"{phase}-{kind}.pt"
            target = dst / "checkpoints" / f.name
            if f.exists() and not target.exists():
                shutil.copy2(f, target)


def run_recipe(data: str, out: str | Path, without: str | None = None, scale: str = "shipped",
               threads: int = 0, seed: int = 0, progress: bool = True, cache: str = "",
               workers: int = 0) -> dict:
    """Train the steps not yet finished; returns each step's run directory and validation total."""
    import json

    from .config import from_dict
    from .data import index_frames
    from .train import Trainer

    out = Path(out)
    refs, _ = index_frames(data)
    species = sorted({r.species for r in refs})
    done = {}
    t0 = time.monotonic()
    for i, (step, d) in enumerate(step_configs(data, out, species, without, scale, threads, seed, cache, workers), 1):
        cfg = from_dict(d, f"recipe step {step}")
        run_dir = Path(cfg.run.out) / cfg.run.name
        if not (run_dir / "model.pt").exists():
            if progress:
                print(f"[{i}/{len(STEPS)}] {cfg.run.name}  ({time.monotonic() - t0:.0f} s so far)", flush=True)
            if step == "fine":
                _carry_branch_phases(run_dir.parent / run_dir.name.replace("recipe-fine", "recipe-stride4", 1), run_dir)
            Trainer(cfg, run_dir, progress=progress).run()
        metrics = json.loads((run_dir / "metrics.json").read_text()) if (run_dir / "metrics.json").exists() else {}
        final = metrics.get("final") or {}
        done[step] = {"run_dir": str(run_dir), "validation_total": final.get("total_accuracy_tree")}
    return {"steps": done, "without": without, "seconds": round(time.monotonic() - t0, 1)}
