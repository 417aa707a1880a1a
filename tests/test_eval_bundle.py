"""`arborseg eval BUNDLE --data DIR`: a model bundle scored through the edge graph, settings of that graph via --set."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ROOT, arborseg

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

pytest.importorskip("onnxruntime")


@pytest.mark.slow
def test_bundle_eval_runs_the_default_graph_and_takes_graph_settings():
    from training.evaluate import evaluate_bundle

    args = (ROOT / "models" / "default", ROOT / "data" / "demo")
    ra = evaluate_bundle(*args, limit=3, overrides=["hha.resolution=model"])
    rb = evaluate_bundle(*args, limit=3)  # the default graph: HHA at model/2
    assert ra["images"] == rb["images"] == 3 and ra["noise"] == "none"
    # the same frames and pixels, through HHA at another size
    assert np.asarray(rb["confusion"]).sum() == np.asarray(ra["confusion"]).sum() == 3 * 256 * 212
    assert rb["confusion"] != ra["confusion"]


@pytest.mark.slow
def test_bundle_eval_cli_graph_settings():
    p = arborseg("eval", "models/default", "--data", "data/demo", "--limit", "2", "--json", "--set",
                 "hha.resolution=model", "--set", "hha.resolution=big")
    assert p.returncode == 2  # the last setting wins, and is checked before anything runs
    assert p.stderr.strip().splitlines() == [
        "arborseg: error: hha.resolution: expected frame, model, model/N or WxH (e.g. 256x212), got 'big'"]
    p = arborseg("eval", "models/default", "--data", "data/demo", "--limit", "2", "--json", "--set",
                 "hha.resolution=model", timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout)["graph_settings"] == ["hha.resolution=model"]


@pytest.mark.slow
def test_bundle_eval_records_its_report_in_the_bundle(tmp_path):
    import shutil

    bundle = tmp_path / "bundle"
    shutil.copytree(ROOT / "models" / "default", bundle)
    before = json.loads((bundle / "model.json").read_text())
    p = arborseg("eval", bundle, "--data", "data/demo", "--limit", "2", "--json", "--record", "demo_kinect",
                 "--noise", "kinect", timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    rep = json.loads(p.stdout)
    meta = json.loads((bundle / "model.json").read_text())
    got = meta["evaluation"]["demo_kinect"]
    assert got["total_accuracy_tree"] == rep["total_accuracy_tree"] and got["images"] == 2
    assert got["noise"] == "kinect" and got["merged_4class_total"] == rep["merged_4class"]["total_accuracy_tree"]
    assert "--record demo_kinect" in got["command"] and "INT8 path" in got["cpu"]
    # the main evaluation and the other summaries are kept
    assert meta["evaluation"]["total_accuracy_tree"] == before["evaluation"]["total_accuracy_tree"]
    assert meta["evaluation"]["kinect_noise"] == before["evaluation"]["kinect_noise"]
    p = arborseg("eval", bundle, "--data", "data/demo", "--limit", "2", "--json", "--record", "test", timeout=300)
    meta = json.loads((bundle / "model.json").read_text())
    assert meta["evaluation"]["total_accuracy_tree"] == json.loads(p.stdout)["total_accuracy_tree"]
    assert meta["evaluation"]["images"] == 2 and meta["evaluation"]["demo_kinect"] == got  # summaries stay
    assert {k: v for k, v in meta.items() if k != "evaluation"} == {k: v for k, v in before.items() if k != "evaluation"}
