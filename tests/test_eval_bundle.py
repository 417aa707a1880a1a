"""`arborseg eval BUNDLE --data DIR`: a model bundle scored through the edge graph, settings of that graph via --set."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ROOT, arborseg

pytest.importorskip("onnxruntime")


@pytest.mark.slow
def test_bundle_eval_runs_the_default_graph_and_takes_graph_settings():
    a = arborseg("eval", "models/default", "--data", "data/demo", "--limit", "3", "--json", "--set",
                 "hha.resolution=model", timeout=300)
    assert a.returncode == 0, a.stderr[-2000:]
    ra = json.loads(a.stdout)
    assert ra["images"] == 3 and ra["noise"] == "none" and ra["graph_settings"] == ["hha.resolution=model"]
    from training.evaluate import evaluate_bundle

    rb = evaluate_bundle(ROOT / "models" / "default", ROOT / "data" / "demo", limit=3)  # the default graph: model/2
    assert "graph_settings" not in rb
    # the same frames and pixels, through HHA at another size
    assert np.asarray(rb["confusion"]).sum() == np.asarray(ra["confusion"]).sum() == 3 * 256 * 212
    assert rb["confusion"] != ra["confusion"]


@pytest.mark.slow
def test_bundle_eval_bad_graph_setting_is_one_line_exit_2(tmp_path):
    p = arborseg("eval", "models/default", "--data", "data/demo", "--set", "hha.resolution=big")
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [
        "arborseg: error: hha.resolution: expected frame, model, model/N or WxH (e.g. 256x212), got 'big'"]
