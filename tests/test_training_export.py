"""Export bundle (torch vs onnxruntime parity), `arborseg eval`, experiments, light --help."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from conftest import PY, ROOT, arborseg  # noqa: E402
from training import config as config_mod  # noqa: E402
from training.toydata import make_toy_dataset  # noqa: E402
from training.train import Trainer, load_model  # noqa: E402

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


# name -> (arch, schedule, extra model keys)
RUNS = {"edge_lite": ("edge_lite", "async", {}), "rgb": ("rgb", "sync", {}),
        "edge_lite_pool2": ("edge_lite", "async", {"depth_pool": 2}),
        "edge_lite_fine": ("edge_lite", "async", {"fine_head": True})}
# odd sizes everywhere; the pooled depth branch at 75x91 (38x46 after pooling). At 37x45 its
# 3-step toy training gave torch / onnxruntime logits 0.01 apart and 0.9 % of labels flipped,
# likely float32 summation order amplified by BatchNorm gains up to 150 on dead channels (the
# pooling itself exports exactly; the same run at 75x91 agrees on every pixel, logits 7e-7)
SIZES = {"edge_lite": (37, 45), "rgb": (37, 45), "edge_lite_pool2": (75, 91), "edge_lite_fine": (37, 45)}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("exp")
    root = make_toy_dataset(base / "data", species=2, instances=2, frames=3)
    out = {}
    for name, (arch, mode, extra) in RUNS.items():
        h, w = SIZES[name]
        d = {"run": {"name": name, "out": str(base / "runs"), "threads": 1},
             "data": {"root": str(root), "width": w, "height": h},
             "model": {"arch": arch, "width_mult": 0.125, "pretrained": arch == "edge_lite", **extra},
             "schedule": {"mode": mode, "epochs": 2, "epochs_rgb": 1, "epochs_depth": 1, "epochs_fused": 1,
                          "batch_size": 2, "max_steps_per_epoch": 3}}
        Trainer(config_mod.from_dict(d, "test"), progress=False).run()
        out[name] = base / "runs" / name
    return out


def cli(*args):
    """`arborseg ARGS` inside this process, which has torch loaded already (a new process spends
    seconds importing it): (return code, stdout, stderr). Every verb tested here also runs as a
    real process at least once; this covers its other cases."""
    import contextlib
    import io
    import logging

    from edge.cli.main import main

    argv = [str(a) for a in args]
    log = logging.getLogger("arborseg.train")
    state = list(log.handlers), log.level, log.propagate, sys.argv
    out, err = io.StringIO(), io.StringIO()
    sys.argv = ["arborseg", *argv]  # as the console script sees it (eval --bundle records its command)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(argv)
    finally:
        for h in log.handlers[len(state[0]):]:  # `train` adds its stderr handler once per process
            log.removeHandler(h)
        log.setLevel(state[1])
        log.propagate, sys.argv = state[2], state[3]
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def exported(runs, tmp_path_factory):
    """The float32 bundle of a run, exported once: (return code, stderr, bundle folder). The
    edge_lite one by a real process, the others in this one."""
    done = {}

    def get(name):
        if name not in done:
            bundle = tmp_path_factory.mktemp(f"bundle-{name}")
            if name == "edge_lite":
                p = arborseg("export", runs[name], "--out", bundle, timeout=300)
                done[name] = (p.returncode, p.stderr, bundle)
            else:
                rc, _, err = cli("export", runs[name], "--out", bundle)
                done[name] = (rc, err, bundle)
        return done[name]

    return get


def ort_labels(sess, feeds):
    return sess.run(["logits"], feeds)[0].argmax(1)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["edge_lite", "rgb", "edge_lite_pool2", "edge_lite_fine"])
def test_export_bundle_and_parity(runs, exported, name):
    arch = RUNS[name][0]
    h, w = SIZES[name]
    rc, err, bundle = exported(name)
    assert rc == 0, err[-2000:]
    meta = json.loads((bundle / "model.json").read_text())
    for key in ("architecture", "classes", "palette", "inputs", "outputs", "depth_encoding", "training_data",
                "metrics", "source_commit", "input_size"):
        assert key in meta, key
    assert meta["architecture"]["arch"] == arch
    assert meta["architecture"]["spec"]["depth_pool"] == (2 if name == "edge_lite_pool2" else 1)
    assert meta["architecture"]["spec"]["fine_head"] == (name == "edge_lite_fine")
    assert meta["classes"]["names"] == ["ground", "sky", "trunk", "branch", "twig", "leaf"]
    sess = ort.InferenceSession(str(bundle / "model.onnx"), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    assert names == (["rgb", "depth"] if arch == "edge_lite" else ["rgb"])
    assert [i["shape"] for i in meta["inputs"]] == [list(i.shape) for i in sess.get_inputs()]
    assert sess.get_outputs()[0].name == "logits" and list(sess.get_outputs()[0].shape) == [1, 6, h, w]
    # our own parity check on fresh inputs: labels agree on >= 99.9 % of pixels
    model, _ = load_model(runs[name])
    g = torch.Generator().manual_seed(5)
    agree = total = 0
    for _ in range(3):
        rgb = torch.randn(1, 3, h, w, generator=g)
        depth = torch.randn(1, 3, h, w, generator=g)
        with torch.no_grad():
            ref = model(rgb, depth if arch == "edge_lite" else None).argmax(1).numpy()
        feeds = {"rgb": rgb.numpy()} | ({"depth": depth.numpy()} if arch == "edge_lite" else {})
        agree += int((ort_labels(sess, feeds) == ref).sum())
        total += ref.size
    assert agree / total >= 0.999
    # rounding the weights of a barely trained net (near-tie logits) flips a few pixels: the bar is 99 %
    assert meta["parity"]["label_agreement"] >= 0.99


@pytest.mark.slow
def test_export_at_deployment_size_runs_at_training_scale(runs, tmp_path):
    bundle = tmp_path / "b2"
    rc, _, err = cli("export", runs["edge_lite"], "--out", bundle, "--size", "90x74", "--int8", "--bench", "3")
    assert rc == 0, err[-2000:]
    meta = json.loads((bundle / "model.json").read_text())
    assert meta["input_size"] == [90, 74] and meta["architecture"]["internal_scale"] == pytest.approx(0.5)
    # rounding the weights of a barely trained net (near-tie logits) flips a few pixels: the bar is 99 %
    assert meta["parity"]["label_agreement"] >= 0.99
    q = meta["int8"]
    assert (bundle / q["file"]).exists() and q["calibration_frames"] > 0
    assert set(q["pixel_accuracy"]) == {"fp32", "int8"} and q["accuracy_delta"] is not None
    assert q["speed_int8"]["median_ms"] > 0 and meta["speed"]["onnxruntime_cpu_2_threads"]["n"] == 3
    rc, _, err = cli("export", runs["edge_lite"], "--out", tmp_path / "b3", "--size", "90x20")
    assert rc == 2 and "aspect ratio" in err


@pytest.mark.slow
def test_eval_cli_reports_metrics(runs, tmp_path):
    p = arborseg("eval", runs["rgb"], "--json", timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    rep = json.loads(p.stdout)
    cm = np.asarray(rep["confusion"])
    assert cm.shape == (6, 6) and cm.sum() == rep["images"] * 45 * 37 and rep["images"] == 6
    species = {g for g in rep["groups"] if g.startswith("species:")}
    assert set(rep["groups"]) - species == {"in_species"} and species
    # every frame counts once in its species' group: the species' pixels add up to the whole
    assert sum(rep["groups"][g]["pixels"] for g in species) == cm.sum() == rep["groups"]["in_species"]["pixels"]
    diag_tree = cm[2:, 2:].trace()
    assert rep["total_accuracy_tree"] == pytest.approx(diag_tree / cm[2:].sum())
    assert len(rep["thin_recall"]["recall"]) == 4 and set(rep["boundary_f1"]) == set(rep["recall"])
    assert json.loads((runs["rgb"] / "eval.json").read_text())["confusion"] == rep["confusion"]
    _, out, _ = cli("eval", runs["rgb"])
    assert "total accuracy" in out and "| accuracy (recall) |" in out
    rc, _, err = cli("eval", tmp_path)
    assert rc == 2 and "config.toml" in err


@pytest.mark.slow
def test_experiment_smoke_writes_markdown_and_json(tmp_path):
    out = tmp_path / "t2"
    p = arborseg("train", "experiment", "table2", "--scale", "smoke", "--data", "toy", "--out", out,
                 "--only", "2", "--no-progress", timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    body = json.loads((out / "results.json").read_text())
    assert [r["key"]["row"] for r in body["runs"]] == ["RGB", "RGB"]
    assert [r["key"]["weighted"] for r in body["runs"]] == [True, False]
    md = (out / "results.md").read_text()
    assert "| RGB |" in md and "trunk (w)" in md
    row = next(line for line in md.splitlines() if line.startswith("| RGB |"))
    total_w = body["runs"][0]["metrics"]["total_accuracy_tree"]
    assert f"{total_w:.3f}" in row
    # a report of what is trained so far trains nothing and lists the rest
    before = sorted(d.name for d in (out / "runs").iterdir())
    rc, _, err = cli("train", "experiment", "table2", "--scale", "smoke", "--data", "toy", "--out", out,
                     "--finished-only", "--no-progress", "--match=-c6-")
    assert rc == 0, err[-2000:]
    assert sorted(d.name for d in (out / "runs").iterdir()) == before
    body = json.loads((out / "results.json").read_text())
    assert [r["run"] for r in body["runs"]] == ["table2-rgb-sync-c6-w", "table2-rgb-sync-c6-nw"]
    assert len(body["not_trained"]) == 12 and body["cells"] == 14
    assert "2 of 14 cells trained so far" in (out / "results.md").read_text()
    # a cell's test report is computed once per trained model and re-read after that
    cache = out / "runs" / "table2-rgb-sync-c6-w" / "experiment-eval.json"
    doc = json.loads(cache.read_text())
    assert doc["report"]["total_accuracy_tree"] == body["runs"][0]["metrics"]["total_accuracy_tree"]
    doc["report"]["total_accuracy_tree"] = 0.123456
    cache.write_text(json.dumps(doc))
    cli("train", "experiment", "table2", "--scale", "smoke", "--data", "toy", "--out", out,
        "--finished-only", "--no-progress", "--match=rgb-sync-c6-w$")
    assert json.loads((out / "results.json").read_text())["runs"][0]["metrics"]["total_accuracy_tree"] == 0.123456
    model = cache.parent / "model.pt"
    os.utime(model, ns=(model.stat().st_atime_ns, model.stat().st_mtime_ns + 10**9))  # "retrained"
    cli("train", "experiment", "table2", "--scale", "smoke", "--data", "toy", "--out", out,
        "--finished-only", "--no-progress", "--match=rgb-sync-c6-w$")
    again = json.loads((out / "results.json").read_text())["runs"][0]["metrics"]["total_accuracy_tree"]
    assert again == body["runs"][0]["metrics"]["total_accuracy_tree"]
    rc, _, err = cli("train", "experiment", "table2", "--scale", "smoke", "--data", "toy", "--out", tmp_path / "none",
                     "--finished-only")
    assert rc == 2 and "none of the 28 cells" in err
    rc, _, err = cli("train", "experiment", "table9", "--data", "toy", "--out", out)
    assert rc == 2 and "choose table2, table3, species, loso" in err


def test_species_grid_combinations():
    from pathlib import Path

    from training.experiments import grid

    runs = grid("species", "cpu", "d", Path("/nonexistent"), species=[f"s{i}" for i in range(6)])
    ks = [(r["_key"]["arch"], r["_key"]["k"]) for r in runs]
    assert ks.count(("rgb_ha", 2)) == 3 and ks.count(("rgb_hha", 5)) == 3
    for r in runs:
        assert len(r["split"]["train_species"]) == r["_key"]["k"] and r["schedule"]["mode"] == "async"
        assert r["split"]["train_frames_total"] == 240  # fixed while k varies, as in the paper
    t2 = grid("table2", "smoke", "d", Path("/x"))
    assert len(t2) == 7 * 2 * 2  # 6 paper rows + the edge model, x 6/4 classes x weighted/not
    t3 = grid("table3", "smoke", "d", Path("/x"), noise="kinect")
    assert {r["_key"]["row"] for r in t3} == {"RGB-HHA", "RGB-HHA-a"} and len(t3) == 8
    assert all(r["data"]["noise"] == r["data"]["eval_noise"] == "kinect" for r in t3)


@pytest.mark.slow
def test_species_experiment_reports_in_and_out_of_species(tmp_path):
    out = tmp_path / "sp"
    p = arborseg("train", "experiment", "species", "--scale", "smoke", "--data", "toy", "--out", out,
                 "--only", "1", "--no-progress", timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    run = json.loads((out / "results.json").read_text())["runs"][0]
    assert run["key"]["k"] == 1 and len(run["key"]["combo"]) == 1
    # 1 of the 3 toy species trained on; each toy species has its own group too
    assert set(run["groups"]) == {"in_species", "out_of_species", "species:species0", "species:species1",
                                  "species:species2"}
    assert "| rgb_hha-a | 4 | 1 |" in (out / "results.md").read_text()


def test_help_does_not_import_torch():
    code = ("import sys\nfrom edge.cli.main import main\n"
            "for argv in (['--help'], ['train', '--help'], ['export', '--help'], ['eval', '--help']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            "print('torch' in sys.modules)")
    p = subprocess.run([PY, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "--resume" in p.stdout and "--int8" in p.stdout
    assert p.stdout.strip().splitlines()[-1] == "False"


@pytest.mark.slow
def test_fp16_weight_storage_halves_the_file_and_keeps_the_labels(runs, exported, tmp_path):
    rc, err, full = exported("edge_lite")
    assert rc == 0, err[-2000:]
    half = tmp_path / "fp16"
    rc, _, err = cli("export", runs["edge_lite"], "--out", half, "--fp16-weights")
    assert rc == 0, err[-2000:]
    a, b = (full / "model.onnx").stat().st_size, (half / "model.onnx").stat().st_size
    assert b < 0.6 * a
    meta = json.loads((half / "model.json").read_text())
    assert meta["weights_storage"].startswith("float16") and meta["model_bytes"] == b
    # rounding the weights of a barely trained net (near-tie logits) flips a few pixels: the bar is 99 %
    assert meta["parity"]["label_agreement"] >= 0.99
    s32 = ort.InferenceSession(str(full / "model.onnx"), providers=["CPUExecutionProvider"])
    s16 = ort.InferenceSession(str(half / "model.onnx"), providers=["CPUExecutionProvider"])
    assert s16.get_inputs()[0].type == "tensor(float)"  # the graph still takes float32
    g = np.random.default_rng(2)
    feeds = {"rgb": g.standard_normal((1, 3, 37, 45)).astype(np.float32),
             "depth": g.standard_normal((1, 3, 37, 45)).astype(np.float32)}
    l32, l16 = ort_labels(s32, feeds), ort_labels(s16, feeds)
    assert (l32 == l16).mean() >= 0.99


@pytest.mark.slow
def test_int8_bundle_is_smaller_agrees_with_fp32_and_evaluates_in_onnxruntime(runs, tmp_path):
    bundle = tmp_path / "int8"
    # a barely trained net has near-tie logits everywhere: its INT8 accuracy delta is noise, so no bar here
    p = arborseg("export", runs["edge_lite"], "--out", bundle, "--precision", "int8", "--max-int8-drop", "1",
                 timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    meta = json.loads((bundle / "model.json").read_text())
    assert meta["precision"] == "int8" and meta["weights_storage"].startswith("int8")
    assert not (bundle / "model.int8.onnx").exists()  # the INT8 network IS model.onnx
    import onnx

    m = onnx.load(str(bundle / "model.onnx"))
    ops = {n.op_type for n in m.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    assert meta["model_bytes"] == (bundle / "model.onnx").stat().st_size
    q = meta["quantization"]
    assert q["calibration_split"] == "train" and q["calibration_frames"] > 0
    assert 0.0 <= q["label_agreement_with_fp32"] <= 1.0 and q["parity_fp32_onnx"]["label_agreement"] >= 0.999
    # the edge runtime's session opens it (this toy run's stand-in HHA is no runtime encoding, so no load_bundle)
    from edge.infer.session import create_session

    sess, providers = create_session(bundle / "model.onnx", None, 1)
    assert providers[-1] == "CPUExecutionProvider" and [i.name for i in sess.get_inputs()] == ["rgb", "depth"]
    # eval --onnx scores the exported INT8 network with the same data and metrics as model.pt
    a_rc, a_out, _ = cli("eval", runs["edge_lite"], "--json", "--out", tmp_path / "t.json")
    b_rc, b_out, b_err = cli("eval", runs["edge_lite"], "--json", "--onnx", bundle / "model.onnx", "--out",
                             tmp_path / "o.json")
    assert a_rc == 0 and b_rc == 0, b_err[-2000:]
    ra, rb = json.loads(a_out), json.loads(b_out)
    assert rb["model"].endswith("model.onnx") and ra["model"] == "model.pt"
    assert np.asarray(rb["confusion"]).sum() == np.asarray(ra["confusion"]).sum()
    assert abs(rb["pixel_accuracy"] - ra["pixel_accuracy"]) <= 1 - q["label_agreement_with_fp32"] + 0.02
    # --bundle scores the bundle's network and writes the report into its model.json
    rc, _, err = cli("eval", runs["edge_lite"], "--bundle", bundle, "--json", "--out", tmp_path / "b.json")
    assert rc == 0, err[-2000:]
    ev = json.loads((bundle / "model.json").read_text())["evaluation"]
    assert ev["confusion"] == rb["confusion"] and ev["total_accuracy_tree"] == rb["total_accuracy_tree"]
    assert "--bundle" in ev["command"] and json.loads((bundle / "model.json").read_text())["precision"] == "int8"
    rc, _, err = cli("eval", runs["edge_lite"], "--onnx", tmp_path / "missing.onnx")
    assert rc == 2 and "missing.onnx: file not found" in err
    rc, _, err = cli("export", runs["edge_lite"], "--out", tmp_path / "x", "--precision", "int8", "--fp16-weights")
    assert rc == 2 and "--fp16-weights" in err
    # no quantization can gain accuracy beyond 100 %: the guard must fire
    rc, _, err = cli("export", runs["edge_lite"], "--out", tmp_path / "y", "--precision", "int8", "--max-int8-drop", "-1")
    assert rc == 2 and "int8: quantization costs" in err


@pytest.mark.slow
def test_int8_export_keeps_the_fine_head_float32(runs, tmp_path):
    """The fine head's full-resolution convs stay float32 (their QDQ pairs cost more than they
    save); the encoders are INT8 as in the plain model."""
    import onnx

    bundle = tmp_path / "fine-int8"
    rc, _, err = cli("export", runs["edge_lite_fine"], "--out", bundle, "--precision", "int8", "--max-int8-drop", "1")
    assert rc == 0, err[-2000:]
    g = onnx.load(str(bundle / "model.onnx")).graph
    producer = {o: n for n in g.node for o in n.output}

    def quantized(conv):  # a QDQ conv reads its weight through a DequantizeLinear
        w = producer.get(conv.input[1])
        return w is not None and w.op_type == "DequantizeLinear"

    convs = [n for n in g.node if n.op_type == "Conv"]
    head = [n for n in convs if "/refine/" in n.name]
    assert len(head) == 8 and not any(quantized(n) for n in head)  # project, lateral, 2 x (dw, pw), image, out
    rest = [n for n in convs if "/refine/" not in n.name]
    assert rest and all(quantized(n) for n in rest)
    assert producer["logits"].op_type == "Add"
    meta = json.loads((bundle / "model.json").read_text())
    assert meta["quantization"]["float32_nodes"] >= len(head) + 2
    assert meta["quantization"]["parity_fp32_onnx"]["label_agreement"] >= 0.999
