"""The bundled default model (models/default) on the bundled recording (data/demo), through the real graph.

Floor: 0.80 total accuracy on tree pixels (trunk, branch, twig, leaf; the paper's measure). Why that number:
the shipped INT8 model reaches 0.823 on the held-out test instances (six unseen trees, clean depth, through
the edge graph; docs/results.md) and 0.862 here; data/demo is sassafras instance 0, a tree whose other
viewpoints were in the training set, replayed with Kinect v2 noise, so it should not score below the
held-out figure by much. 0.80 is 2.3 points under that figure and well above what a model that only knows
leaves would get (checked below). The same floor applies to the held-out evaluation written in model.json.
The graph runs with onnxruntime's default (fused) kernels, so a bundle whose INT8 kernels saturate on the
CPU at hand (0.752 here on an AVX2-only EPYC before its weights were bounded) fails it.
"""
import json

import numpy as np
import pytest

from edge.recording import RecordingReader

from conftest import ROOT, arborseg

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

BUNDLE = ROOT / "models" / "default"
FLOOR = 0.80


@pytest.mark.slow
@pytest.mark.skipif(not (BUNDLE / "model.onnx").exists(), reason="models/default is not in this checkout")
def test_default_model_on_the_bundled_recording(tmp_path):
    p = arborseg("run", "--json", "--set", "graph.mode=sequential", "--set", 'graph.sinks=["recorder"]',
                 "--set", f'recorder.out="{tmp_path / "rec"}"', timeout=300)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    n = len(RecordingReader(ROOT / "data/demo"))
    assert s["frames"] == n and s["drops"] == 0
    acc = s["quality"]["tree_accuracy"]
    gt = np.concatenate([r.frame.gt_labels.ravel() for r in RecordingReader(ROOT / "data/demo")])
    tree = gt[(gt >= 2) & (gt <= 5)]
    only_leaf = float((tree == 5).mean())
    assert acc >= FLOOR and acc > only_leaf + 0.05, (acc, only_leaf)
    # the recorder kept the predictions next to the ground truth, and they are what was counted
    rec = RecordingReader(tmp_path / "rec")
    correct = total = 0
    for r in rec:
        t = (r.frame.gt_labels >= 2) & (r.frame.gt_labels <= 5)
        correct += int((r.pred[t] == r.frame.gt_labels[t]).sum())
        total += int(t.sum())
    assert correct / total == pytest.approx(acc)


def test_default_bundle_is_small_and_describes_itself():
    meta = json.loads((BUNDLE / "model.json").read_text())
    assert (BUNDLE / "model.onnx").stat().st_size + (BUNDLE / "model.json").stat().st_size <= 15 * 2**20
    arch = meta["architecture"]
    # the paper's asynchronous schedule, directly or as the model a joint fine-tuning started from
    assert arch["arch"] == "edge_lite" and (arch["schedule"] == "async" or
                                            "asynchronous" in arch.get("initialised_from", {}).get("bundle", ""))
    assert meta["depth_encoding"]["name"] == "hha" and meta["classes"]["names"][5] == "leaf"
    assert meta["parity"]["label_agreement"] >= 0.99
    # it ships as static INT8, checked against its float32 graph and scored on the held-out split itself
    assert meta["precision"] == "int8" and meta["quantization"]["parity_fp32_onnx"]["label_agreement"] >= 0.999
    ev = meta["evaluation"]
    assert ev["split"] == "test" and ev["images"] == 720 and ev["model"].endswith("model.onnx")
    assert ev["total_accuracy_tree"] >= FLOOR and set(ev["recall"]) == set(meta["classes"]["names"])
