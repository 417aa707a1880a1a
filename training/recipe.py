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


def _phase_rates(run_dir: Path) -> dict[str, float]:
    """Training frames/s of each phase's last finished epoch in RUN_DIR (none: {})."""
    import json

    try:
        epochs = json.loads((run_dir / "metrics.json").read_text())["epochs"]
    except (OSError, ValueError, KeyError):
        return {}
    return {e["phase"]: e["throughput"]["frames_per_s"] for e in epochs if e["throughput"].get("frames_per_s")}


def _threads_of(run_dir: Path) -> int | None:
    """The thread count RUN_DIR's config.toml trains with (none written yet: None)."""
    import tomllib

    try:
        return int(tomllib.loads((run_dir / "config.toml").read_text())["run"]["threads"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def recipe_status(data: str, out: str | Path, without: str | None = None, scale: str = "shipped") -> dict:
    """Where a recipe stands, read from its run folders (nothing is trained): for each step its state
    (done, training, waiting), the training frames it has done and has in all, and its current phase's
    rate (of the epoch under way where a checkpoint inside it says, else of its last epoch); and the frames left with the seconds they take at the rates measured. A phase this recipe has
    not reached takes the rate the same step's phase had in another recipe of the same folder (the
    runs of `recipe-loso` side by side), one trained with this recipe's thread count first; where
    none has, its frames are counted as not yet timed."""
    import json

    import torch

    from .config import from_dict
    from .data import index_frames, split
    from .train import phases_of, throughput

    out = Path(out)
    refs, _ = index_frames(data)
    species = sorted({r.species for r in refs})
    rows, seconds, untimed = [], 0.0, []
    threads = None  # this recipe's, as its latest step folder says: a rate at other threads is another rate
    for step, d in step_configs(data, out, species, without, scale):
        # the file a step starts from exists only once the step before is done; its size does not hang on it
        d.get("model", {}).pop("init_from", None)
        d.get("schedule", {}).pop("distill_from", None)
        cfg = from_dict(d, f"recipe step {step}")
        run_dir = Path(cfg.run.out) / cfg.run.name
        n_train = len(split(refs, cfg.split)[0])
        bs, limit = cfg.schedule.batch_size, cfg.schedule.max_steps_per_epoch
        per_epoch = min(n_train, limit * bs) if limit else n_train
        phases = phases_of(cfg)
        if step == "fine":  # the recipe carries step 1's branch phases over as they are
            phases = [(p, e) for p, e in phases if p == "fused"]
        finished = json.loads((run_dir / "metrics.json").read_text())["epochs"] \
            if (run_dir / "metrics.json").exists() else []
        own = _phase_rates(run_dir)
        own_threads = _threads_of(run_dir)
        threads = threads if own_threads is None else own_threads
        others = [r for r in sorted(run_dir.parent.glob(f"recipe-{step}*"))
                  if r != run_dir and (r.name == f"recipe-{step}" or r.name.startswith(f"recipe-{step}-without-"))]
        others.sort(key=lambda r: threads is not None and _threads_of(r) != threads)  # stable: same threads first
        siblings = [_phase_rates(r) for r in others]
        done_model = (run_dir / "model.pt").exists()
        total = sum(e for _, e in phases) * per_epoch
        done_frames, where, rate = 0, "", None
        for phase, epochs in phases:
            mine = [e for e in finished if e["phase"] == phase]
            phase_done = sum(int(e["samples"]) for e in mine[:epochs])
            phase_rate = own.get(phase)
            last = run_dir / "checkpoints" / f"{phase}-last.pt"
            if not done_model and len(mine) < epochs and last.exists():
                # an epoch's end writes no position (metrics.json holds that epoch); a stop inside one does
                pos = torch.load(last, map_location="cpu", weights_only=True).get("position")
                if pos and int(pos["epoch"]) == len(mine):  # inside the epoch after the finished ones
                    phase_done += int(pos["samples"])
                    # the epoch under way is the rate of now; a finished one may have shared the machine
                    phase_rate = throughput(pos)["frames_per_s"] or phase_rate
            phase_rate = phase_rate or next((r[phase] for r in siblings if r.get(phase)), None)
            left = 0 if done_model else epochs * per_epoch - phase_done
            done_frames += phase_done
            if left and not where:
                where, rate = f"phase {phase}, epoch {min(len(mine) + 1, epochs)} of {epochs}", phase_rate
            if left and phase_rate:
                seconds += left / phase_rate
            elif left:
                untimed.append(f"{step} {phase}")
        state = "done" if done_model else "training" if done_frames else "waiting"
        rows.append({"step": step, "run": str(run_dir), "state": state, "where": where,
                     "frames_done": total if done_model else done_frames, "frames": total, "frames_per_s": rate})
    left = sum(r["frames"] - r["frames_done"] for r in rows)
    return {"without": without, "steps": rows, "frames_left": left, "seconds_left": seconds, "untimed": untimed}


def format_status(name: str, status: dict) -> str:
    """STATUS (recipe_status) as lines for a person: one per step, then the time left."""
    lines = [f"{name}:"]
    for i, r in enumerate(status["steps"], 1):
        where = ""
        if r["state"] == "training" and r["where"]:
            rate = "" if r["frames_per_s"] is None else f", {r['frames_per_s']:.1f} frames/s"
            where = f" ({r['where']}{rate})"
        lines.append(f"  [{i}/{len(status['steps'])}] {r['step']:8s} {r['state']:8s} {r['frames_done']:>7,} of "
                     f"{r['frames']:>7,} frames{where}")
    if not status["frames_left"]:
        lines.append("  done")
    elif status["untimed"]:
        timed = f"at least {status['seconds_left'] / 3600:.1f} h; " if status["seconds_left"] >= 180 else ""
        lines.append(f"  {status['frames_left']:,} frames left: {timed}not yet timed here: "
                     f"{', '.join(status['untimed'])}")
    else:
        lines.append(f"  {status['frames_left']:,} frames left: about {status['seconds_left'] / 3600:.1f} h at the "
                     f"rates measured")
    return "\n".join(lines)
