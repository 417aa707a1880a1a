"""The shipped recipe's leave-one-species-out rows end to end, as one resumable job
(`arborseg train recipe-loso`), sized for a machine with a GPU and many cores:

1. the data, unless given: sim-v2 at 256x212, instances 00-03 and 05 (training, validation) and
   04 (test) of every species, as docs/results.md generates it;
2. `arborseg train recipe` on all species and without each named species, one process each, as many
   side by side as the cores hold at --threads each (on a GPU they share it), the rest queued;
3. each run's final model exported as the shipped bundle is (static INT8);
4. each bundle scored on the test split through the default graph (`arborseg eval BUNDLE --json`), with
   clean depth and with Kinect v2 noise (`--noise kinect`);
5. ``loso.json``: for each left-out species, its test accuracy from the model that never saw it
   against the one trained on all species (the in-species figure of the same recipe), clean and noisy.

Every part that exists is kept (finished data, finished recipe steps, bundles, reports), so the
job is run again until it is done. The commands are the project's CLI, run with this Python.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from .recipe import LAST

#: the depth each bundle is scored with: the report's file suffix -> `arborseg eval` arguments
NOISES = {"": (), "-kinect": ("--noise", "kinect")}

#: what each scale generates, trains and accepts: "smoke" checks the plumbing in seconds
SCALES = {
    "shipped": {"size": "256x212", "frames": 120, "val_frames": 40, "max_int8_drop": None},
    "smoke": {"size": "64x52", "frames": 2, "val_frames": 2, "max_int8_drop": "1"},
}
ALL = "all"


class JobError(RuntimeError):
    """A step of the job failed: the message names it and its log; ``tail`` holds the log's last lines."""

    def __init__(self, msg: str, tail: str = "") -> None:
        super().__init__(msg)
        self.tail = tail


def arborseg_command(*args) -> list[str]:
    """The project's CLI with this Python (where a wheel was installed with --target, it finds it too)."""
    return [sys.executable, "-m", "edge.cli.main", *map(str, args)]


def _run(cmd: list[str], log: Path, what: str) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("ab") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc:
        raise JobError(f"{what}: exit {rc} (log {log})", _tail(log))


def _tail(log: Path, lines: int = 15) -> str:
    try:
        return "\n".join(log.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def generate_data(out: Path, scale: str, workers: int) -> tuple[Path, Path]:
    """sim-v2's training+validation and test folders under OUT/data (each made once)."""
    sc = SCALES[scale]
    data = out / "data"
    trainval, test = data / "sim-v2-trainval", data / "sim-v2-test"
    parts = [(trainval, "0-3", sc["frames"], "trainval"), (trainval, "5-5", sc["val_frames"], "val"),
             (test, "4-4", sc["frames"], "test")]
    for folder, instances, frames, name in parts:
        done = data / f".{name}.done"
        if done.exists():
            continue
        _run(arborseg_command("sim", "generate", "--species", "all", "--instances", instances, "--frames", frames,
                              "--size", sc["size"], "--workers", workers, "--seed", 0, "--out", folder),
             out / "logs" / f"generate-{name}.log", f"sim generate ({name})")
        done.write_text("")
    return trainval, test


def recipes_at_once(threads: int, models: int) -> int:
    """How many of MODELS recipes train at once by default. With THREADS torch threads each, as many as
    fill this machine's cores without two sharing one: more would only slice the same cores finer and
    delay every result alike. With THREADS 0 (each takes every core, as on a GPU, which they share),
    all of them."""
    import os

    if threads <= 0:
        return max(1, models)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, cores // threads)


def run_name(model: str) -> str:
    """The recipe's last run for MODEL (ALL, or the species it leaves out)."""
    return f"recipe-{LAST}" if model == ALL else f"recipe-{LAST}-without-{model}"


def train_all(trainval: Path, out: Path, models: list[str], scale: str, threads: int, workers: int,
              cache: Path, progress: bool, parallel: int = 0) -> dict[str, float]:
    """The recipe for each of MODELS (ALL or a species to leave out), PARALLEL of them at a time (0: as
    `recipes_at_once` says), the rest queued in order; the seconds of each one trained now. Each failure
    is reported as it happens; the others train on (their work is kept). A stop of the job (a signal,
    Ctrl-C) stops every recipe, so a second job never trains beside a first."""
    import signal

    def stop(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    if parallel <= 0:
        parallel = recipes_at_once(threads, len(models))
    queued = [m for m in models if not (out / "loso-recipe" / "runs" / run_name(m) / "model.pt").exists()]
    running: dict[str, tuple[subprocess.Popen, Path, float]] = {}
    seconds, failed = {}, []
    previous = signal.signal(signal.SIGTERM, stop)
    stopped_recipes = []
    try:
        while queued or running:
            while queued and len(running) < parallel:
                m = queued.pop(0)
                cmd = arborseg_command("train", "recipe", "--data", trainval, "--out", out / "loso-recipe",
                                       "--scale", scale, "--threads", threads, "--workers", workers,
                                       "--cache", cache, "--no-progress", *(() if m == ALL else ("--without", m)))
                log = out / "logs" / f"recipe-{m}.log"
                log.parent.mkdir(parents=True, exist_ok=True)
                with log.open("ab") as f:
                    running[m] = (subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT), log, time.monotonic())
                if progress:
                    print(f"recipe-loso: training {m} (log {log}){f'; {len(queued)} queued' if queued else ''}",
                          flush=True)
            time.sleep(1)
            for m, (proc, log, t0) in list(running.items()):
                if proc.poll() is None:
                    continue
                del running[m]
                seconds[m] = round(time.monotonic() - t0, 1)
                if proc.returncode:
                    failed.append((f"recipe {m}: exit {proc.returncode} (log {log})", _tail(log)))
                if progress:
                    print(f"recipe-loso: {m} {'failed' if proc.returncode else 'trained'} in {seconds[m]:.0f} s",
                          flush=True)
    except KeyboardInterrupt:
        stopped_recipes = list(running)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
        for proc, _, _ in running.values():
            proc.terminate()
        for proc, _, _ in running.values():
            proc.wait()
        if stopped_recipes:
            print(f"arborseg train recipe-loso: stopped; the recipes under way ({', '.join(stopped_recipes)}) "
                  f"checkpointed where they were, and the same command continues the job", file=sys.stderr)
    if failed:
        raise JobError("; ".join(m for m, _ in failed), "\n".join(t for _, t in failed))
    return seconds


def export_and_score(test: Path, out: Path, models: list[str], scale: str) -> dict[str, dict[str, dict]]:
    """Each run's INT8 bundle (made once) and its reports on the test split (each made once), clean and
    with each of NOISES, keyed by noise suffix then model; the models side by side (the quantizer and the
    graph are single-threaded for the most part)."""
    from concurrent.futures import ThreadPoolExecutor

    drop = SCALES[scale]["max_int8_drop"]

    def one(m: str) -> dict[str, dict]:
        bundle = out / "bundles" / m
        if not bundle.is_dir():
            # written beside and renamed when whole: a stopped export is never taken for a bundle
            partial = out / "bundles" / f".{m}.partial"
            shutil.rmtree(partial, ignore_errors=True)
            _run(arborseg_command("export", out / "loso-recipe" / "runs" / run_name(m), "--out", partial,
                                  "--precision", "int8", *(() if drop is None else ("--max-int8-drop", drop))),
                 out / "logs" / f"export-{m}.log", f"export {m}")
            partial.rename(bundle)
        reports = {}
        for suffix, noise in NOISES.items():
            report = out / "reports" / f"test-{m}{suffix}.json"
            if not report.exists():
                report.parent.mkdir(parents=True, exist_ok=True)
                _run(arborseg_command("eval", bundle, "--data", test, *noise, "--json", "--out", report),
                     out / "logs" / f"eval-{m}{suffix}.log", f"eval {m}{suffix}")
            reports[suffix] = json.loads(report.read_text())
        return reports

    with ThreadPoolExecutor(max_workers=len(models)) as pool:
        futures = {m: pool.submit(one, m) for m in models}
    errors = [e for e in (f.exception() for f in futures.values()) if e is not None]
    if errors:
        raise JobError("; ".join(str(e) for e in errors), "\n".join(getattr(e, "tail", "") for e in errors))
    return {suffix: {m: f.result()[suffix] for m, f in futures.items()} for suffix in NOISES}


def summarise(reports: dict[str, dict], left_out: list[str]) -> dict:
    """Per left-out species: its test group's totals (6 and 4 classes) from the model without it
    and from the model trained on all species, and the difference in points."""
    rows = {}
    for s in left_out:
        try:
            kept, out = reports[ALL]["groups"][s], reports[s]["groups"][s]
        except KeyError:
            raise JobError(f"no test group {s!r} in the reports (the test split's species: "
                           f"{', '.join(sorted(reports[ALL].get('groups', {})))})") from None
        row = {"trained_on_all": kept["total_accuracy_tree"], "left_out": out["total_accuracy_tree"],
               "trained_on_all_4class": kept["merged_4class_total"], "left_out_4class": out["merged_4class_total"]}
        row["points"] = round(100 * (row["left_out"] - row["trained_on_all"]), 2)
        row["points_4class"] = round(100 * (row["left_out_4class"] - row["trained_on_all_4class"]), 2)
        rows[s] = row
    mean = {k: sum(r[k] for r in rows.values()) / len(rows) for k in ("points", "points_4class")} if rows else {}
    return {"species": rows, "mean_points": mean,
            "test_total": {m: r["total_accuracy_tree"] for m, r in reports.items()}}


def summarise_noises(reports: dict[str, dict[str, dict]], left_out: list[str]) -> dict:
    """`summarise` of the clean reports at the top level, and of each noisy set under its name
    (``kinect``: the same rows with Kinect v2 noise on the depth)."""
    body = summarise(reports[""], left_out)
    for suffix, by_model in reports.items():
        if suffix:
            body[suffix.lstrip("-")] = summarise(by_model, left_out)
    return body


def run_job(out: str | Path, left_out: list[str], data: str | None = None, test: str | None = None,
            scale: str = "shipped", threads: int = 0, workers: int = 4, gen_workers: int = 0,
            cache: str = "", progress: bool = True, parallel: int = 0) -> dict:
    import os

    from edge.atomic import atomic_write

    from .data import index_frames

    if scale not in SCALES:
        raise ValueError(f"--scale: unknown {scale!r} for recipe-loso; choose one of {', '.join(SCALES)}")
    if parallel < 0:
        raise ValueError(f"--parallel: {parallel} recipes at once; give 1 or more (0: as many as the cores hold)")
    left_out = list(dict.fromkeys(left_out))  # one run per species, never two on one run folder
    if not left_out:
        raise ValueError("--without: name the species to leave out (comma-separated)")
    if (data is None) != (test is None):
        raise ValueError("--data and --test go together (training+validation and test folders); "
                         "give both, or neither to generate them")
    out = Path(out)
    t0 = time.monotonic()
    if data is None:
        trainval, test_dir = generate_data(out, scale, gen_workers or os.cpu_count() or 1)
    else:
        trainval, test_dir = Path(data), Path(test)
        for flag, p in (("--data", trainval), ("--test", test_dir)):
            if not p.is_dir():
                raise ValueError(f"{flag}: {p} is not a folder")
    species = sorted({r.species for r in index_frames(trainval)[0]})
    unknown = [s for s in left_out if s not in species]
    if unknown:
        raise ValueError(f"--without: {', '.join(unknown)} not among the species of {trainval} ({', '.join(species)})")
    models = [ALL, *left_out]
    seconds = train_all(trainval, out, models, scale, threads, workers, Path(cache) if cache else out / "hha-cache",
                        progress, parallel)
    reports = export_and_score(test_dir, out, models, scale)
    body = summarise_noises(reports, left_out) | {"scale": scale, "training_seconds": seconds,
                                                  "seconds": round(time.monotonic() - t0, 1),
                                                  "data": str(trainval), "test": str(test_dir)}
    atomic_write(out / "loso.json", json.dumps(body, indent=1))
    return body


def job_status(out: str | Path, left_out: list[str], data: str | None = None, scale: str = "shipped") -> str:
    """Where the job in OUT stands, as lines for a person (`recipe-loso --status`): each recipe's steps
    and time left, then the bundles and reports made. LEFT_OUT: the job's species (none: those its run
    folders name)."""
    from .recipe import STEPS, format_status, recipe_status

    out = Path(out)
    runs = out / "loso-recipe" / "runs"
    trainval = Path(data) if data else out / "data" / "sim-v2-trainval"
    if not trainval.is_dir():
        raise ValueError(f"--status: {trainval} is not a folder (the job's training data: "
                         f"{'--data' if data else 'not generated yet'})")
    if not left_out:
        prefix = f"recipe-{STEPS[0]}-without-"
        left_out = sorted(p.name[len(prefix):] for p in runs.glob(prefix + "*") if p.is_dir())
    lines = []
    for m in [ALL, *dict.fromkeys(left_out)]:
        status = recipe_status(str(trainval), out / "loso-recipe", None if m == ALL else m, scale)
        lines.append(format_status("all species" if m == ALL else f"without {m}", status))
    made = [m for m in [ALL, *left_out] if (out / "bundles" / m / "model.onnx").exists()]
    scored = [m for m in [ALL, *left_out] if (out / "reports" / f"test-{m}.json").exists()]
    lines.append(f"bundles exported: {', '.join(made) or 'none'}; scored: {', '.join(scored) or 'none'}; "
                 f"loso.json: {'written' if (out / 'loso.json').exists() else 'not yet'}")
    return "\n".join(lines)
