"""`arborseg train recipe`: the shipped model's six steps on toy data, each from the one before,
leaving a species out, and a second run that finds everything done."""
from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from conftest import arborseg  # noqa: E402

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

STEPS = ("stride4", "fine", "fast", "head", "joint", "long")


@pytest.fixture(scope="module")
def toy3(tmp_path_factory):
    from training.toydata import make_toy_dataset

    return make_toy_dataset(tmp_path_factory.mktemp("toy3") / "data", species=3, instances=2, frames=3,
                            width=48, height=40)


def _model(run):
    return torch.load(run / "model.pt", weights_only=True)


def test_recipe_chains_its_steps_without_a_species_and_resumes_as_done(toy3, tmp_path):
    out = tmp_path / "out"
    args = ("train", "recipe", "--data", toy3, "--out", out, "--scale", "smoke", "--without", "species0",
            "--threads", "1", "--no-progress", "--cache", tmp_path / "cache")
    p = arborseg(*args, timeout=600, check=True)
    body = json.loads(p.stdout.strip().splitlines()[-1])
    runs = {s: out / "runs" / f"recipe-{s}-without-species0" for s in STEPS}
    assert [body["steps"][s]["run_dir"] for s in STEPS] == [str(r) for r in runs.values()]
    for s, run in runs.items():
        cfg = tomllib.loads((run / "config.toml").read_text())
        assert cfg["split"]["train_species"] == ["species1", "species2"], s
        assert cfg["data"]["cache"] == str(tmp_path / "cache"), s
    assert any((tmp_path / "cache").rglob("*.npy"))  # the steps read their HHA from one cache
    init = {s: tomllib.loads((runs[s] / "config.toml").read_text())["model"]["init_from"] for s in STEPS}
    assert init == {"stride4": "", "fine": str(runs["stride4"] / "model.pt"),
                    "fast": str(runs["fine"] / "model.pt"), "head": str(runs["fast"] / "model.pt"),
                    "joint": str(runs["head"] / "model.pt"), "long": str(runs["joint"] / "model.pt")}
    joint = tomllib.loads((runs["joint"] / "config.toml").read_text())["schedule"]
    assert (joint["trainable"], joint["distill_from"]) == ("all", str(runs["fast"] / "model.pt"))
    # step 2 trains only the fused phase: its branch phases are step 1's, byte for byte
    for f in ("rgb-final.pt", "depth-final.pt"):
        assert (runs["fine"] / "checkpoints" / f).read_bytes() == (runs["stride4"] / "checkpoints" / f).read_bytes()
    # step 4: the narrower head, every other tensor as step 3 left it
    fast, head = _model(runs["fast"]), _model(runs["head"])
    spec = head["meta"]["spec"]
    assert (spec["fine_width2"], spec["fine_width1"], spec["rgb_scale"], spec["depth_pool"]) == (16, 8, 0.5, 4)
    assert head["model"]["refine.out.weight"].shape[1] == 8 and fast["model"]["refine.out.weight"].shape[1] == 16
    kept = [k for k in head["model"] if not k.startswith("refine.")]
    assert kept and all(torch.equal(head["model"][k], fast["model"][k]) for k in kept)
    # step 5: every layer trains; the head keeps step 4's widths
    final = _model(runs["joint"])
    assert final["meta"]["spec"]["fine_width1"] == 8
    assert not torch.equal(final["model"]["fusion.0.weight"], head["model"]["fusion.0.weight"])
    # step 6: every layer again, from the labels alone, BatchNorm statistics as step 5 left them
    long = tomllib.loads((runs["long"] / "config.toml").read_text())["schedule"]
    assert (long["trainable"], long["distill_from"], long["freeze_bn"], long["lr"]) == ("all", "", True, 0.002)
    last = _model(runs["long"])
    assert not torch.equal(last["model"]["fusion.0.weight"], final["model"]["fusion.0.weight"])
    bn = [k for k in last["model"] if k.endswith("running_mean")]
    assert bn and all(torch.equal(last["model"][k], final["model"][k]) for k in bn)
    stamps = {s: (r / "model.pt").stat().st_mtime_ns for s, r in runs.items()}
    p = arborseg(*args, timeout=300, check=True)
    assert {s: (r / "model.pt").stat().st_mtime_ns for s, r in runs.items()} == stamps  # nothing retrained
    assert "[1/6]" not in p.stdout
    _check_status(toy3, out, runs)


def _check_status(data, out, runs):
    """`--status` on the finished recipe, then on a copy whose last step is gone, with another recipe's
    last step beside it to time the rest by."""
    import shutil

    from training.recipe import recipe_status

    status = recipe_status(str(data), out, "species0", "smoke")
    assert [r["state"] for r in status["steps"]] == ["done"] * 6 and status["frames_left"] == 0
    for r in status["steps"]:  # the frames a step has in all are the frames its epochs trained
        epochs = json.loads((Path(r["run"]) / "metrics.json").read_text())["epochs"]
        trained = [e for e in epochs if r["step"] != "fine" or e["phase"] == "fused"]
        assert r["frames"] == sum(e["samples"] for e in trained) > 0, r
    p = arborseg("train", "recipe", "--data", data, "--out", out, "--scale", "smoke", "--without", "species0",
                 "--status", timeout=120, check=True)
    assert p.stdout.count(" done ") == 6 and p.stdout.rstrip().endswith("done"), p.stdout
    part = out.parent / "part"
    shutil.copytree(out, part)
    shutil.rmtree(part / "runs" / runs["long"].name)
    shutil.copytree(runs["long"], part / "runs" / "recipe-long")  # the same step of the recipe on all species
    status = recipe_status(str(data), part, "species0", "smoke")
    long = status["steps"][-1]
    assert (long["state"], long["frames_done"], status["untimed"]) == ("waiting", 0, [])
    assert status["frames_left"] == long["frames"]
    rate = json.loads((runs["long"] / "metrics.json").read_text())["epochs"][-1]["throughput"]["frames_per_s"]
    assert status["seconds_left"] == pytest.approx(long["frames"] / rate)
    # beside it, a sibling run at this recipe's thread count: its rate times the step, not the one at other threads
    other = part / "runs" / "recipe-long"
    config = (other / "config.toml").read_text()
    threads = tomllib.loads(config)["run"]["threads"]
    (other / "config.toml").write_text(re.sub(r"(?m)^threads = \d+$", f"threads = {threads + 1}", config, count=1))
    assert tomllib.loads((other / "config.toml").read_text())["run"]["threads"] == threads + 1
    metrics = json.loads((other / "metrics.json").read_text())
    for e in metrics["epochs"]:
        e["throughput"]["frames_per_s"] = rate / 3
    (other / "metrics.json").write_text(json.dumps(metrics))
    assert recipe_status(str(data), part, "species0", "smoke")["seconds_left"] == pytest.approx(long["frames"] * 3 / rate)
    shutil.copytree(runs["long"], part / "runs" / "recipe-long-without-species9")
    assert recipe_status(str(data), part, "species0", "smoke")["seconds_left"] == pytest.approx(long["frames"] / rate)
    shutil.rmtree(part / "runs" / "recipe-long-without-species9")
    shutil.rmtree(part / "runs" / "recipe-long")
    status = recipe_status(str(data), part, "species0", "smoke")
    assert status["untimed"] == ["long full"] and status["seconds_left"] == 0
    p = arborseg("train", "recipe", "--data", data, "--out", part, "--scale", "smoke", "--without", "species0",
                 "--status", timeout=120, check=True)
    assert f"{long['frames']:,} frames left: not yet timed here: long full" in p.stdout, p.stdout
    # a recipe stopped at an epoch's end: its last checkpoint holds no position, metrics.json has the epochs
    import copy

    from training import recipe

    shutil.rmtree(part)
    shutil.copytree(out, part)
    (part / "runs" / runs["stride4"].name / "model.pt").unlink()
    longer = copy.deepcopy(recipe.SCALES)
    longer["smoke"]["schedule"].update(epochs_rgb=2, epochs_depth=2, epochs_fused=2)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(recipe, "SCALES", longer)
        status = recipe_status(str(data), part, "species0", "smoke")
    step1 = status["steps"][0]
    epochs = json.loads((runs["stride4"] / "metrics.json").read_text())["epochs"]
    assert "position" not in torch.load(runs["stride4"] / "checkpoints" / "rgb-last.pt", weights_only=True)
    assert (step1["state"], step1["where"]) == ("training", "phase rgb, epoch 2 of 2")
    assert step1["frames_done"] == sum(e["samples"] for e in epochs) and step1["frames"] == 2 * step1["frames_done"]


def test_recipe_errors_are_one_line(toy3, tmp_path):
    p = arborseg("train", "recipe", "--data", toy3, "--out", tmp_path, "--without", "oak", timeout=120)
    assert p.returncode == 2 and p.stderr.strip().count("\n") == 0
    assert "--without: 'oak' is not a species" in p.stderr and "species0" in p.stderr
    p = arborseg("train", "recipe", "--data", toy3, timeout=60)
    assert p.returncode == 2 and "--out" in p.stderr
    p = arborseg("train", "recipe", "--data", toy3, "--out", tmp_path, "--scale", "cpu", timeout=60)
    assert p.returncode == 2 and "--scale: unknown 'cpu' for the recipe" in p.stderr


def test_the_wheel_carries_every_config_the_recipe_reads(tmp_path):
    """A non-editable install (a wheel on a GPU machine) runs the recipe from its own copy of training/configs."""
    import subprocess
    import sys
    import zipfile
    from pathlib import Path

    import shutil

    from training.recipe import CONFIGS

    root = Path(__file__).resolve().parents[1]
    # built from a copy of the sources: a build/ folder left in the checkout would carry stale files
    src = tmp_path / "src"
    skip_top = {".git", ".venv", "build", "arborseg.egg-info", ".whl", "data", "models", "docs", "tests"}
    shutil.copytree(root, src, ignore=lambda d, names: [n for n in names if n == "__pycache__" or (
        Path(d) == root and n in skip_top)])
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(tmp_path), str(src)], check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("arborseg-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    wanted = {f"training/configs/{f.name}" for f in CONFIGS.glob("*.toml")}
    assert {"training/configs/edge_lite_async.toml", "training/configs/edge_fast_head.toml"} <= wanted
    assert wanted <= names, sorted(wanted - names)
