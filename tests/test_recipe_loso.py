"""`arborseg train recipe-loso`: the shipped recipe on all species and without one, side by side,
each exported INT8 and scored on a test split through the default graph, summarised in loso.json."""
from __future__ import annotations

import json
import tomllib

import pytest

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

pytest.importorskip("torch")

from conftest import arborseg  # noqa: E402

from training.recipe_loso import JobError, summarise, summarise_noises  # noqa: E402


def _report(groups: dict[str, tuple[float, float]]) -> dict:
    return {"total_accuracy_tree": 0.5, "groups": {g: {"total_accuracy_tree": a, "merged_4class_total": b}
                                                   for g, (a, b) in groups.items()}}


def test_summary_compares_each_left_out_species_with_the_model_trained_on_all():
    reports = {"all": _report({"oak": (0.80, 0.90), "elm": (0.70, 0.75)}),
               "oak": _report({"oak": (0.74, 0.88), "elm": (0.72, 0.76)}),
               "elm": _report({"oak": (0.81, 0.90), "elm": (0.71, 0.70)})}
    body = summarise(reports, ["oak", "elm"])
    assert body["species"]["oak"] == {"trained_on_all": 0.80, "left_out": 0.74, "trained_on_all_4class": 0.90,
                                      "left_out_4class": 0.88, "points": -6.0, "points_4class": -2.0}
    assert (body["species"]["elm"]["points"], body["species"]["elm"]["points_4class"]) == (1.0, -5.0)
    assert body["mean_points"] == pytest.approx({"points": -2.5, "points_4class": -3.5})
    with pytest.raises(JobError, match="no test group 'ash'.*elm, oak"):
        summarise(reports, ["ash"])


def test_noisy_reports_get_rows_of_their_own_beside_the_clean_ones():
    clean = {"all": _report({"oak": (0.80, 0.90)}), "oak": _report({"oak": (0.74, 0.88)})}
    kinect = {"all": _report({"oak": (0.70, 0.85)}), "oak": _report({"oak": (0.72, 0.80)})}
    body = summarise_noises({"": clean, "-kinect": kinect}, ["oak"])
    assert body["species"] == summarise(clean, ["oak"])["species"]
    assert body["kinect"]["species"]["oak"] == {"trained_on_all": 0.70, "left_out": 0.72,
                                                "trained_on_all_4class": 0.85, "left_out_4class": 0.80,
                                                "points": 2.0, "points_4class": -5.0}
    assert body["kinect"]["mean_points"] == pytest.approx({"points": 2.0, "points_4class": -5.0})


def _fake_recipes(monkeypatch, tmp_path, fail: str = "") -> Path:
    """Each recipe a short real process that writes when it started and ended (FAIL's exits 3)."""
    import sys

    from training import recipe_loso

    marks = tmp_path / "marks"
    marks.mkdir()
    script = ("import pathlib, sys, time; m = sys.argv[-1] if '--without' in sys.argv else 'all'; "
              f"f = pathlib.Path({str(marks)!r}) / m; f.write_text(repr(time.time())); time.sleep(1.5); "
              f"f.write_text(f.read_text() + ' ' + repr(time.time())); sys.exit(3 if m == {fail!r} else 0)")
    monkeypatch.setattr(recipe_loso, "arborseg_command", lambda *args: [sys.executable, "-c", script, *map(str, args)])
    return marks


def _spans(marks: Path) -> dict[str, tuple[float, float]]:
    return {f.name: tuple(map(float, f.read_text().split())) for f in marks.iterdir()}


def test_recipes_beyond_the_parallel_count_wait_for_a_free_slot(monkeypatch, tmp_path):
    from training.recipe_loso import recipes_at_once, train_all

    marks = _fake_recipes(monkeypatch, tmp_path)
    done = tmp_path / "job" / "loso-recipe" / "runs" / "recipe-long-without-elm"
    done.mkdir(parents=True)
    (done / "model.pt").write_bytes(b"trained")
    seconds = train_all(tmp_path / "data", tmp_path / "job", ["all", "oak", "elm", "ash"], "smoke", 1, 0,
                        tmp_path / "cache", progress=False, parallel=2)
    assert set(seconds) == {"all", "oak", "ash"}  # elm's recipe had finished: not started again
    span = _spans(marks)
    assert set(span) == {"all", "oak", "ash"}
    assert span["oak"][0] < span["all"][1] and span["all"][0] < span["oak"][1]  # the first two side by side
    assert span["ash"][0] >= min(span["all"][1], span["oak"][1])  # the third once one of them ended
    assert all(seconds[m] >= 1.5 for m in seconds)
    assert recipes_at_once(0, 5) == 5  # every core to each recipe (a GPU they share): all at once
    assert recipes_at_once(1, 5) == max(1, len(__import__("os").sched_getaffinity(0)))
    assert recipes_at_once(10**6, 5) == 1


def test_a_failed_recipe_frees_its_slot_and_the_queue_trains_on(monkeypatch, tmp_path):
    from training.recipe_loso import train_all

    marks = _fake_recipes(monkeypatch, tmp_path, fail="oak")
    with pytest.raises(JobError, match=r"^recipe oak: exit 3 \(log .*recipe-oak\.log\)$"):
        train_all(tmp_path / "data", tmp_path / "job", ["oak", "elm"], "smoke", 1, 0, tmp_path / "cache",
                  progress=False, parallel=1)
    span = _spans(marks)
    assert span["elm"][0] >= span["oak"][1]  # one at a time, in the order given
    assert (tmp_path / "job" / "logs" / "recipe-elm.log").exists()


def test_a_stopped_job_ends_its_recipes_and_says_how_to_go_on(monkeypatch, tmp_path, capsys):
    import os
    import signal
    import threading

    from training.recipe_loso import train_all

    marks = _fake_recipes(monkeypatch, tmp_path)
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM))  # a service manager's stop
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            train_all(tmp_path / "data", tmp_path / "job", ["all", "oak", "elm"], "smoke", 1, 0, tmp_path / "cache",
                      progress=False, parallel=2)
    finally:
        timer.cancel()
    # the two under way were ended before their 1.5 s were over (no end mark); the queued one never started
    assert {m: len(v.split()) for m, v in ((f.name, f.read_text()) for f in marks.iterdir())} == {"all": 1, "oak": 1}
    assert capsys.readouterr().err == ("arborseg train recipe-loso: stopped; the recipes under way (all, oak) "
                                       "checkpointed where they were, and the same command continues the job\n")


def test_bad_arguments_are_one_line_errors(tmp_path):
    for args, msg in [((), "--out"), (("--out", tmp_path), "--without"),
                      (("--out", tmp_path, "--without", "x", "--data", tmp_path), "--data and --test go together"),
                      (("--out", tmp_path, "--without", "x", "--scale", "huge"), "--scale: unknown 'huge'"),
                      (("--out", tmp_path, "--without", "x", "--parallel", "-1"), "--parallel: -1 recipes"),
                      (("--out", tmp_path, "--status"), "sim-v2-trainval is not a folder (the job's training data: "
                                                        "not generated yet)")]:
        p = arborseg("train", "recipe-loso", *args)
        assert p.returncode == 2, (args, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1 and msg in p.stderr, p.stderr


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """Three toy species, instances 0 (training) and 1 (validation); the test split links instance 1
    of each as a folder of recordings."""
    from training.toydata import make_toy_dataset

    root = tmp_path_factory.mktemp("loso")
    make_toy_dataset(root / "data", species=3, instances=2, frames=3, width=48, height=40)
    test = root / "test"
    test.mkdir()
    for s in range(3):
        (test / f"species{s}_inst1").symlink_to(root / "data" / f"species{s}" / "inst1")
    return root / "data", test


@pytest.mark.slow
def test_job_trains_exports_scores_and_resumes_as_done(toy, tmp_path):
    data, test = toy
    out = tmp_path / "job"
    # a species named twice is one run (two would train into one run folder at once)
    args = ("train", "recipe-loso", "--out", out, "--without", "species0,species0", "--data", data, "--test", test,
            "--scale", "smoke", "--threads", "1", "--workers", "0", "--no-progress")
    p = arborseg("train", "recipe-loso", "--out", out, "--without", "species9", "--data", data, "--test", test)
    assert p.returncode == 2 and "--without: species9 not among the species" in p.stderr, p.stderr
    body = json.loads(arborseg(*args, timeout=900, check=True).stdout.strip().splitlines()[-1])
    runs = out / "loso-recipe" / "runs"
    assert set(body["training_seconds"]) == {"all", "species0"}
    assert tomllib.loads((runs / "recipe-long-without-species0" / "config.toml").read_text())["split"][
        "train_species"] == ["species1", "species2"]
    assert "train_species" not in tomllib.loads((runs / "recipe-long" / "config.toml").read_text()).get("split", {})
    reports = {w: json.loads((out / "reports" / f"test-{w}.json").read_text()) for w in ("all", "species0")}
    for w, rep in reports.items():
        bundle = json.loads((out / "bundles" / w / "model.json").read_text())
        assert bundle["precision"] == "int8", w
        assert set(rep["groups"]) == {"species0", "species1", "species2"}, w
        assert rep["images"] == 9 and all(g["pixels"] == 3 * 48 * 40 for g in rep["groups"].values()), w
    row = body["species"]["species0"]
    assert row["left_out"] == reports["species0"]["groups"]["species0"]["total_accuracy_tree"]
    assert row["trained_on_all"] == reports["all"]["groups"]["species0"]["total_accuracy_tree"]
    assert row["left_out_4class"] == reports["species0"]["groups"]["species0"]["merged_4class_total"]
    # the same bundles scored again with Kinect v2 noise on the depth: reports and rows of their own
    noisy = {w: json.loads((out / "reports" / f"test-{w}-kinect.json").read_text()) for w in ("all", "species0")}
    assert {r["noise"] for r in reports.values()} == {"none"} and {r["noise"] for r in noisy.values()} == {"kinect"}
    assert noisy["all"]["images"] == 9
    krow = body["kinect"]["species"]["species0"]
    assert krow["left_out"] == noisy["species0"]["groups"]["species0"]["total_accuracy_tree"]
    assert krow["trained_on_all"] == noisy["all"]["groups"]["species0"]["total_accuracy_tree"]
    assert json.loads((out / "loso.json").read_text()) == body
    # the two bundles are different networks: the left-out one never trained on species0
    bundles = out / "bundles"
    assert sorted(p.name for p in bundles.iterdir()) == ["all", "species0"]  # each renamed whole, none partial
    assert (bundles / "all" / "model.onnx").read_bytes() != (bundles / "species0" / "model.onnx").read_bytes()
    # run again: nothing is trained, exported or scored anew
    before = {f: f.stat().st_mtime_ns for f in (out / "reports").iterdir()} | {
        f: f.stat().st_mtime_ns for f in (out / "bundles").rglob("model.onnx")}
    again = json.loads(arborseg(*args, timeout=300, check=True).stdout.strip().splitlines()[-1])
    assert again["training_seconds"] == {} and again["species"] == body["species"]
    assert {f: f.stat().st_mtime_ns for f in before} == before
    # where the job stands: both recipes done, both bundles made and scored
    st = arborseg("train", "recipe-loso", "--out", out, "--data", data, "--scale", "smoke", "--status",
                  timeout=120, check=True).stdout
    assert st.count(" done ") == 12 and "without species0:" in st and "all species:" in st, st
    assert st.rstrip().endswith("bundles exported: all, species0; scored: all, species0; loso.json: written"), st


@pytest.mark.slow
def test_a_failing_recipe_stops_the_job_with_its_log(toy, tmp_path):
    data, test = toy
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    p = arborseg("train", "recipe-loso", "--out", tmp_path / "job", "--without", "species1", "--data", data,
                 "--test", test, "--scale", "smoke", "--threads", "1", "--cache", blocker / "cache", "--no-progress",
                 timeout=300)
    assert p.returncode == 1, p.stderr
    first = p.stderr.splitlines()[0]
    assert first.startswith("arborseg: error: train recipe-loso: recipe "), first
    # both recipes failed, each named with its log (in the order they ended)
    assert "recipe all: exit 2 (log " in first and "recipe-all.log" in first, first
    assert "recipe species1: exit 2 (log " in first and "recipe-species1.log" in first, first
    # then the logs' last lines: the recipes' own one-line reason
    assert p.stderr.count(f"arborseg: error: data.cache: cannot keep the cache in {blocker / 'cache'}") == 2
    assert not (tmp_path / "job" / "loso.json").exists() and not (tmp_path / "job" / "bundles").exists()


def _processes_naming(text: str, parent: int | None = None) -> list[int]:
    """Processes whose command line holds TEXT (only PARENT's children, if given: a child forked to run
    git inherits its parent's command line until it execs)."""
    from pathlib import Path

    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if text in (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace") and (
                        parent is None or int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == parent):
                    pids.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return pids


@pytest.mark.slow
def test_stopping_the_job_stops_its_recipes(toy, tmp_path):
    """A second job must never train beside a first one's orphans: SIGTERM ends the recipes too."""
    import signal
    import subprocess
    import sys
    import time

    from conftest import ROOT, Lines

    data, test = toy
    out = tmp_path / "job"
    proc = subprocess.Popen([sys.executable, "-m", "edge.cli.main", "train", "recipe-loso", "--out", str(out),
                             "--without", "species0", "--data", str(data), "--test", str(test), "--scale", "smoke",
                             "--threads", "1", "--workers", "0"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        Lines(proc.stdout).wait_for(lambda line: "training species0" in line, timeout=120)
        recipes = _processes_naming(f"--out {out / 'loso-recipe'}", parent=proc.pid)
        assert len(recipes) == 2, [open(f"/proc/{p}/cmdline", "rb").read() for p in recipes]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 130
        deadline = time.monotonic() + 10
        while _processes_naming(f"--out {out / 'loso-recipe'}") and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _processes_naming(f"--out {out / 'loso-recipe'}") == []
        assert not (out / "loso.json").exists()
    finally:
        proc.kill()
        proc.wait()
