"""`arborseg eval BUNDLE --data DIR`: a model bundle scored through the edge graph, settings of that graph via --set."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ROOT, arborseg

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
