import json

import cv2
import numpy as np
import pytest

from edge.config import ConfigError, load_config
from edge.infer.bundle import BUNDLE_FORMAT, BUNDLE_VERSION, BundleError, load_bundle, write_model_json
from edge.infer.tensors import labels_from_logits, to_input
from edge.stage import StageContext
from edge.stages.infer import InferConfig, InferenceStage

from tiny_model import make_bundle, reference_labels

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

pytest.importorskip("onnx")


class Counts:
    def __init__(self):
        self.c = {}

    def __call__(self, k, n=1):
        self.c[k] = self.c.get(k, 0) + n


def open_stage(path, **kw):
    st = InferenceStage(InferConfig(bundle=str(path), **kw))
    counts = Counts()
    st.open(StageContext("infer", count=counts))
    return st, counts


def with_hha(frame, seed=3):
    rng = np.random.default_rng(seed)
    return frame.derive(hha=rng.integers(0, 256, frame.shape + (3,), dtype=np.uint8))


def test_stage_labels_match_a_numpy_forward_pass(tmp_path, frame_factory):
    w_rgb, w_d = make_bundle(tmp_path / "m", width=64, height=48)
    st, counts = open_stage(tmp_path / "m", confidence=True)
    f = with_hha(frame_factory(1))
    out = st.process(f)
    ref, z = reference_labels(f.rgb, f.hha, w_rgb, w_d)
    assert np.array_equal(out.labels, ref)
    assert out.seq == f.seq and out.t_capture_ns == f.t_capture_ns and out.hha is f.hha
    p = np.exp(z - z.max(0)) / np.exp(z - z.max(0)).sum(0)
    np.testing.assert_allclose(out.confidence, p.max(0), rtol=1e-4)
    tree = f.gt_labels >= 2
    assert counts.c["gt_tree_px"] == tree.sum()
    assert counts.c["gt_tree_correct"] == (tree & (ref == f.gt_labels)).sum()
    assert sum(counts.c[f"pred_px_{n}"] for n in ("ground", "sky", "trunk", "branch", "twig", "leaf")) == ref.size


def test_resizes_to_the_model_and_back(tmp_path, frame_factory):
    w_rgb, w_d = make_bundle(tmp_path / "m", width=32, height=24)
    st, _ = open_stage(tmp_path / "m")
    f = with_hha(frame_factory(2))
    out = st.process(f)
    rgb_s = cv2.resize(np.ascontiguousarray(f.rgb), (32, 24), interpolation=cv2.INTER_AREA)
    hha_s = cv2.resize(np.ascontiguousarray(f.hha), (32, 24), interpolation=cv2.INTER_NEAREST)
    ref, _ = reference_labels(rgb_s, hha_s, w_rgb, w_d)
    assert out.labels.shape == (48, 64)
    assert np.array_equal(out.labels, cv2.resize(ref, (64, 48), interpolation=cv2.INTER_NEAREST))


def test_missing_hha_is_a_clear_error(tmp_path, frame_factory):
    make_bundle(tmp_path / "m")
    st, _ = open_stage(tmp_path / "m")
    with pytest.raises(ValueError, match="needs a 'normalized' depth input but frame.hha is missing"):
        st.process(frame_factory(0))
    bad = frame_factory(0).derive(hha=np.zeros((48, 64, 2), np.uint8))
    with pytest.raises(ValueError, match="frame.hha has 2 channels, model tiny-0 expects 3"):
        st.process(bad)


def test_fallback_to_cpu_provider(tmp_path, frame_factory):
    make_bundle(tmp_path / "m", depth_channels=0)
    st, counts = open_stage(tmp_path / "m", providers=["CUDAExecutionProvider"])
    assert st.providers[0] == "CPUExecutionProvider" and counts.c.get("provider_fallback") == 1
    assert st.process(frame_factory(0)).labels.shape == (48, 64)


def test_bundle_errors(tmp_path):
    with pytest.raises(BundleError, match="model bundle not found"):
        load_bundle(tmp_path / "none")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BundleError, match=r"empty/model.json: missing file"):
        load_bundle(tmp_path / "empty")
    make_bundle(tmp_path / "m")
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    bad = json.loads(json.dumps(meta))
    del bad["depth_encoding"]["ranges"]
    (tmp_path / "m" / "model.json").write_text(json.dumps(bad))
    with pytest.raises(BundleError, match="depth_encoding.ranges: the 'hha' encoding needs its training ranges"):
        load_bundle(tmp_path / "m")
    bad = json.loads(json.dumps(meta))
    bad["depth_encoding"]["name"] = "standin_hha"
    (tmp_path / "m" / "model.json").write_text(json.dumps(bad))
    with pytest.raises(BundleError, match="depth_encoding.name: 'standin_hha' is not an encoding this runtime computes"):
        load_bundle(tmp_path / "m")
    bad = json.loads(json.dumps(meta))
    bad["inputs"][1]["shape"] = [1, 2, 24, 32]
    bad["inputs"][1]["normalisation"].update(mean=[0, 0], std=[1, 1])
    (tmp_path / "m" / "model.json").write_text(json.dumps(bad))
    with pytest.raises(BundleError, match="input 'depth' has 2 channels, encoding 'hha' has 3"):
        load_bundle(tmp_path / "m")
    (tmp_path / "m" / "model.json").write_text("{not json")
    with pytest.raises(BundleError, match="model.json: not valid JSON"):
        load_bundle(tmp_path / "m")


def test_write_model_json_stamps_the_format_first_and_leaves_no_temporary_file(tmp_path):
    make_bundle(tmp_path / "m")
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    fields = {k: v for k, v in meta.items() if k not in ("format", "version")}
    assert write_model_json(tmp_path / "m", dict(fields, note="amended")) == tmp_path / "m" / "model.json"
    doc = json.loads((tmp_path / "m" / "model.json").read_text())
    assert list(doc)[:3] == ["format", "version", "run"]
    assert (doc["format"], doc["version"]) == (BUNDLE_FORMAT, BUNDLE_VERSION) == ("arborseg-model-bundle", 1)
    assert doc["note"] == "amended" and doc["inputs"] == meta["inputs"]
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["model.json", "model.onnx"]
    b = load_bundle(tmp_path / "m" / "model.json")
    assert (b.model_id, b.width, b.height, b.depth_encoding, b.output_kind) == ("tiny-0", 32, 24, "normalized", "logits")


def test_corrupt_onnx_fails_at_open(tmp_path):
    make_bundle(tmp_path / "m")
    (tmp_path / "m" / "model.onnx").write_bytes(b"\x08\x01garbage" * 10)
    with pytest.raises(BundleError, match=r"model.onnx: cannot load the ONNX model"):
        open_stage(tmp_path / "m")


def test_onnx_inputs_must_match_model_json(tmp_path):
    make_bundle(tmp_path / "m", rgb_name="image")
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    meta["inputs"][0]["name"] = "rgb"
    (tmp_path / "m" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match=r"has inputs \['depth', 'image'\], but model.json expects an input 'rgb'"):
        open_stage(tmp_path / "m")
    make_bundle(tmp_path / "s", width=32, height=24)
    meta = json.loads((tmp_path / "s" / "model.json").read_text())
    meta["input_size"] = [40, 24]
    for d in meta["inputs"]:
        d["shape"][3] = 40
    (tmp_path / "s" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match=r"input 'rgb' has shape \[1, 3, 24, 32\], but model.json says \[1, 3, 24, 40\]"):
        open_stage(tmp_path / "s")


def test_class_table_mismatch_is_a_config_error(tmp_path):
    from edge.classes import FOUR

    make_bundle(tmp_path / "m", depth_channels=0, classes=FOUR, k=4)
    text = f'[graph]\nsource = "scene"\nstages = ["infer"]\nsinks = ["null"]\n[infer]\nbundle = "{tmp_path / "m"}"\n'
    with pytest.raises(ConfigError, match=r"^infer: .*model.json has classes tree4/v1 .* this stage's classes is tree6/v1"):
        load_config(text=text)


def test_tensor_helpers():
    img = np.full((4, 6, 3), 255, np.uint8)
    x = to_input(img, 6, 4, [0.5] * 3, [0.5] * 3)
    assert x.shape == (1, 3, 4, 6) and np.allclose(x, 1.0)
    logits = np.zeros((1, 3, 2, 2), np.float32)
    logits[0, 2] = 1.0
    lab, conf = labels_from_logits(logits, True)
    assert lab.tolist() == [[2, 2], [2, 2]]
    np.testing.assert_allclose(conf, np.e / (np.e + 2), rtol=1e-6)


@pytest.mark.parametrize("channels", [1, 2, 3])
def test_to_input_is_per_channel_scale_and_shift_in_nchw(channels):
    rng = np.random.default_rng(channels)
    img = rng.integers(0, 256, (5, 7, channels), np.uint8)
    mean, std = rng.random(channels).tolist(), (rng.random(channels) + 0.1).tolist()
    x = to_input(img if channels > 1 else img[..., 0], 7, 5, mean, std, scale=1 / 255)
    mul = np.float32(1 / 255) / np.asarray(std, np.float32)
    shift = np.asarray(mean, np.float32) / np.asarray(std, np.float32)
    want = (img.astype(np.float32) * mul - shift).transpose(2, 0, 1)[None]
    assert x.dtype == np.float32 and x.flags["C_CONTIGUOUS"] and x.shape == (1, channels, 5, 7)
    assert np.array_equal(x, want)  # the same float32 arithmetic, bit for bit


def test_argmax_channels_matches_numpy_ties_included():
    from edge.infer.tensors import argmax_channels

    rng = np.random.default_rng(3)
    z = rng.integers(0, 4, (6, 9, 11)).astype(np.float32)  # few values: many ties
    assert np.array_equal(argmax_channels(z), np.argmax(z, axis=0).astype(np.uint8))
    z = rng.standard_normal((6, 5, 7)).astype(np.float32)
    assert np.array_equal(argmax_channels(z), np.argmax(z, axis=0))


def test_intra_op_threads_do_not_spin_by_default(tmp_path):
    from edge.infer.session import create_session

    make_bundle(tmp_path / "m", depth_channels=0)
    spin = "session.intra_op.allow_spinning"
    sess, _ = create_session(tmp_path / "m" / "model.onnx", None, threads=2)
    assert sess.get_session_options().get_session_config_entry(spin) == "0"
    sess, _ = create_session(tmp_path / "m" / "model.onnx", None, threads=2, spin=True)
    assert sess.get_session_options().get_session_config_entry(spin) == "1"


def test_graph_with_inference_records_predictions(tmp_path):
    from edge.recording import RecordingReader

    from conftest import arborseg

    make_bundle(tmp_path / "m", depth_channels=0, width=48, height=40)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"""
[graph]
source = "scene"
stages = ["infer"]
sinks = ["recorder"]
[scene]
frames = 4
width = 64
height = 48
[infer]
bundle = "{tmp_path / 'm'}"
[recorder]
out = "{tmp_path / 'rec'}"
""")
    p = arborseg("run", "--config", cfg, "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["frames"] == 4 and s["stages"]["infer"]["counters"]["gt_tree_px"] > 0
    r = RecordingReader(tmp_path / "rec")
    st, _ = open_stage(tmp_path / "m")
    for rec in r:
        assert rec.pred is not None
        assert np.array_equal(rec.pred, st.process(rec.frame).labels)


def test_quality_figures_from_counters():
    from edge.metrics import quality

    q = quality({"infer": {"counters": {"pred_px_leaf": 30, "pred_px_sky": 70, "gt_tree_px": 40, "gt_tree_correct": 30}}})
    assert q == {"class_fractions": {"leaf": 0.3, "sky": 0.7}, "tree_accuracy": 0.75}


def test_hha_stage_must_match_the_bundle(tmp_path):
    make_bundle(tmp_path / "m")
    base = f'[graph]\nsource = "scene"\nstages = ["hha", "infer"]\nsinks = ["null"]\n[infer]\nbundle = "{tmp_path / "m"}"\n'
    load_config(text=base)  # defaults agree with the bundle: normalized, default ranges
    with pytest.raises(ConfigError, match=r"^infer: hha.encoding is 'ha', but .*model.json wants depth encoding 'normalized'"):
        load_config(text=base + "[hha]\nencoding = 'ha'\n")
    with pytest.raises(ConfigError, match=r"^infer: hha ranges .*'depth_max': 12.0.* differ from the training ranges"):
        load_config(text=base + "[hha]\ndepth_max = 12.0\n")
    load_config(text=base + f'[hha]\ndepth_max = 12.0\nbundle = "{tmp_path / "m"}"\n')  # the bundle's win


def test_hha_stage_reads_encoding_and_ranges_from_the_bundle(tmp_path, frame_factory):
    from edge.depth.hha import HhaRanges, hha
    from edge.stages.hha import HhaConfig, HhaStage

    make_bundle(tmp_path / "m", depth_channels=2, encoding="ha")
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    meta["depth_encoding"]["ranges"]["depth_max"] = 9.0
    (tmp_path / "m" / "model.json").write_text(json.dumps(meta))
    st = HhaStage(HhaConfig(bundle=str(tmp_path / "m")))
    st.open(StageContext("hha"))
    f = frame_factory(3)
    out = st.process(f)
    want = hha(f.depth, f.intrinsics, encoding="ha", gravity=f.gravity, camera_height=f.camera_height,
               ranges=HhaRanges(depth_max=9.0))
    assert out.hha.shape == (48, 64, 2) and np.array_equal(out.hha, want)


def test_optimization_setting_runs_the_graph_as_written_and_bad_values_are_config_errors(tmp_path, frame_factory):
    import onnxruntime as ort

    make_bundle(tmp_path / "m", depth_channels=0)
    levels = {}
    labels = {}
    frame = frame_factory(0)
    for name in ("all", "disabled"):
        st, _ = open_stage(tmp_path / "m", optimization=name)
        levels[name] = st.session.get_session_options().graph_optimization_level
        labels[name] = st.process(frame).labels
    assert levels == {"all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
                      "disabled": ort.GraphOptimizationLevel.ORT_DISABLE_ALL}
    assert np.array_equal(labels["all"], labels["disabled"])  # a float32 graph: the same labels either way
    text = (f'[graph]\nsource = "scene"\nstages = ["infer"]\nsinks = ["null"]\n[infer]\nbundle = "{tmp_path / "m"}"\n'
            'optimization = "fastest"\n')
    with pytest.raises(ConfigError, match=r"infer\.optimization: expected one of all, basic, disabled, got 'fastest'"):
        load_config(text=text)
