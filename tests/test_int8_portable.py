"""INT8 numerics that hold on every CPU: the shipped bundle, the requantize tool, the self-test at open().

The fused uint8 x int8 kernels of onnxruntime on x86 without VNNI saturate 16-bit pair sums when a
weight's magnitude exceeds 64; the unfused graph (ORT_DISABLE_ALL) computes what the QDQ graph says on
every CPU. The bundle shipped before this check had weights up to 127: 92 % of its labels on data/demo
agreed between the two on an AVX2-only EPYC, tree accuracy 0.75 instead of 0.87.
"""
import json
import shutil

import numpy as np
import pytest

from conftest import ROOT, arborseg
from tiny_model import make_bundle

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

BUNDLE = ROOT / "models" / "default"


def _session(path, optimization):
    from edge.infer.session import create_session

    return create_session(path, ["CPUExecutionProvider"], threads=1, optimization=optimization)[0]


def _demo_inputs(bundle_dir, every=6):
    """Network inputs of data/demo frames, made by the graph's own cleanup and hha stages."""
    from training.quantize import probe_images

    from edge.infer.bundle import load_bundle
    from edge.infer.selftest import feeds
    from edge.recording import RecordingReader

    b = load_bundle(bundle_dir)
    n = len(RecordingReader(ROOT / "data/demo"))
    return b, [feeds(b, *probe_images(bundle_dir, ROOT / "data/demo", i)) for i in range(0, n, every)]


def test_shipped_weights_cannot_saturate_any_kernel():
    """Instruction-set independent: every int8 conv weight within +-64."""
    import onnx

    from training.quantize import REDUCED_WEIGHT_MAX, weight_range

    assert weight_range(onnx.load(str(BUNDLE / "model.onnx"))) <= REDUCED_WEIGHT_MAX
    meta = json.loads((BUNDLE / "model.json").read_text())
    assert meta["quantization"]["weight_range"]["after"] <= REDUCED_WEIGHT_MAX
    assert meta["self_test"]["file"] == "probe.npz" and (BUNDLE / "probe.npz").is_file()


@pytest.mark.slow
def test_shipped_bundle_fused_kernels_match_the_unfused_graph_on_the_demo_recording():
    """ORT_ENABLE_ALL (what the edge runs) against ORT_DISABLE_ALL (the graph as written) on this CPU."""
    b, inputs = _demo_inputs(BUNDLE)
    fused, unfused = _session(b.onnx_path, "all"), _session(b.onnx_path, "disabled")
    same = total = 0
    for f in inputs:
        a = fused.run(["logits"], f)[0].argmax(1)
        u = unfused.run(["logits"], f)[0].argmax(1)
        same += int((a == u).sum())
        total += a.size
    assert same / total >= 0.99, same / total


def test_float_graph_of_the_shipped_bundle_labels_as_the_qdq_graph():
    """float_graph keeps the activations' clamping (the quantizer folded ReLU6 into the Q ranges)."""
    import onnx

    from training.quantize import float_graph

    from edge.infer.bundle import load_bundle
    from edge.infer.selftest import feeds, load_probe

    b = load_bundle(BUNDLE)
    probe = load_probe(b)
    f = feeds(b, probe["rgb"], probe["depth"])
    import onnxruntime as ort

    fp = ort.InferenceSession(float_graph(onnx.load(str(b.onnx_path))).SerializeToString(),
                              providers=["CPUExecutionProvider"])
    labels = fp.run(["logits"], f)[0].argmax(1)[0]
    assert (labels == probe["labels"]).mean() >= 0.98


def _infer_stage(bundle, **kw):
    from edge.metrics import GraphMetrics
    from edge.stage import StageContext
    from edge.stages.infer import InferConfig, InferenceStage

    m = GraphMetrics()
    m.add_stage("infer", "stage")
    stage = InferenceStage(InferConfig(bundle=str(bundle), threads=1, **kw))
    stage.open(StageContext("infer", count=m.counter("infer")))
    return stage, m.stages["infer"].counters


def test_shipped_bundle_passes_its_self_test_here():
    stage, counters = _infer_stage(BUNDLE)
    assert stage.self_test is not None and stage.self_test.ok, stage.self_test
    assert stage.self_test.checksum_delta < 0.5
    assert "self_test_fallback" not in counters and "self_test_missing" not in counters


def _tiny_with_probe(path, seed=0):
    from edge.infer.bundle import load_bundle
    from edge.infer.selftest import make_probe

    make_bundle(path, seed=seed)
    b = load_bundle(path)
    rng = np.random.default_rng(seed)
    entry = make_probe(b, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
                       rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    return b, entry


def _tamper_probe(path, flip_share):
    z = dict(np.load(path / "probe.npz"))
    lab = z["labels"].copy()
    n = int(lab.size * flip_share)
    lab.ravel()[:n] = (lab.ravel()[:n] + 1) % 6
    z["labels"] = lab
    np.savez_compressed(path / "probe.npz", **z)


def test_self_test_refuses_a_session_that_labels_the_probe_differently(tmp_path):
    from edge.infer.bundle import BundleError

    _tiny_with_probe(tmp_path / "b")
    stage, _ = _infer_stage(tmp_path / "b", self_test="refuse")
    assert stage.self_test.agreement == 1.0
    _tamper_probe(tmp_path / "b", 0.25)  # 75 % agree: below the 99 % bar
    with pytest.raises(BundleError) as e:
        _infer_stage(tmp_path / "b", self_test="refuse")
    msg = str(e.value)
    assert "self-test failed on this CPU" in msg and "75.0 %" in msg and "INT8 path" in msg
    assert "arborseg requantize" in msg and "\n" not in msg
    # fallback: the unfused graph labels the probe the same (wrong reference), so it refuses too
    with pytest.raises(BundleError, match="unfused it still matches only 75.0 %"):
        _infer_stage(tmp_path / "b", self_test="fallback")
    stage, counters = _infer_stage(tmp_path / "b", self_test="off")
    assert stage.self_test is None


def test_self_test_falls_back_to_the_unfused_graph(tmp_path, monkeypatch):
    """A CPU whose fused kernels diverge cannot be had on every CI machine: the first probe run
    (the fused session's) is made to report 60 % agreement; the second, real one runs the unfused
    session."""
    from edge.infer import selftest
    from edge.stages import infer

    _tiny_with_probe(tmp_path / "b")
    real = selftest.run_probe
    seen = []

    def first_fails(bundle, session):
        r = real(bundle, session)
        seen.append(session.get_session_options().graph_optimization_level)
        return selftest.ProbeResult(0.6, 1.0) if len(seen) == 1 else r

    monkeypatch.setattr(infer, "run_probe", first_fails)
    stage, counters = _infer_stage(tmp_path / "b")
    import onnxruntime as ort

    assert seen == [ort.GraphOptimizationLevel.ORT_ENABLE_ALL, ort.GraphOptimizationLevel.ORT_ENABLE_BASIC]
    assert counters["self_test_fallback"] == 1 and stage.self_test.agreement == 1.0
    assert stage.session.get_session_options().graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_BASIC


def _tiny_variant(path, k=6, nan=False, stride=1):
    """The tiny network with another class count, a NaN weight or a strided (smaller) output."""
    import onnx
    from onnx import numpy_helper

    make_bundle(path, k=k)
    m = onnx.load(str(path / "model.onnx"))
    if nan:
        w = numpy_helper.to_array(m.graph.initializer[0]).copy()
        w[0, 0, 0, 0] = np.nan
        m.graph.initializer[0].CopyFrom(numpy_helper.from_array(w, m.graph.initializer[0].name))
    if stride != 1:
        for n in m.graph.node:
            if n.op_type == "Conv":
                n.attribute.append(onnx.helper.make_attribute("strides", [stride, stride]))
        del m.graph.output[0].type.tensor_type.shape.dim[:]
    onnx.save(m, str(path / "model.onnx"))
    meta = json.loads((path / "model.json").read_text())
    if k != 6:
        from edge.classes import SIX

        meta["classes"] = SIX.to_dict()  # model.json promises the six-class table; the graph has k
    (path / "model.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("variant,expect", [
    (dict(k=8), "promises [1, 6, 24, 32]"),
    (dict(k=4), "promises [1, 6, 24, 32]"),
    (dict(nan=True), "NaN or infinite"),
    (dict(stride=2), "has shape [1, 6, 12, 16]"),
])
def test_a_network_that_breaks_the_bundle_contract_is_refused_at_open(tmp_path, variant, expect):
    from edge.infer.bundle import BundleError

    _tiny_variant(tmp_path / "b", **variant)
    with pytest.raises(BundleError, match=expect.replace("[", r"\[").replace("]", r"\]")):
        _infer_stage(tmp_path / "b", self_test="off")


def test_a_frame_with_nonfinite_logits_is_dropped_and_counted(tmp_path, frame_factory):
    """Finite on zeros at open, NaN on a real frame: the frame yields no labels (hints go stale, never 'clear')."""
    import onnx
    from onnx import helper

    make_bundle(tmp_path / "b")
    m = onnx.load(str(tmp_path / "b" / "model.onnx"))
    # logits + log(1 - max(rgb input)): log(1) = 0 on the warm-up's zeros, NaN on a frame whose
    # normalised rgb reaches above 1
    out = m.graph.node[-1].output[0]
    m.graph.node[-1].output[0] = "raw"
    m.graph.initializer.extend([onnx.numpy_helper.from_array(np.array(-1.0, np.float32), "minus1"),
                                onnx.numpy_helper.from_array(np.array(1.0, np.float32), "one")])
    m.graph.node.extend([helper.make_node("ReduceMax", ["rgb"], ["mx"], keepdims=0),
                         helper.make_node("Mul", ["mx", "minus1"], ["neg"]),
                         helper.make_node("Add", ["neg", "one"], ["arg"]),
                         helper.make_node("Log", ["arg"], ["maybe_nan"]),
                         helper.make_node("Add", ["raw", "maybe_nan"], [out])])
    onnx.save(m, str(tmp_path / "b" / "model.onnx"))
    stage, counters = _infer_stage(tmp_path / "b", self_test="off")
    from edge.frame import Intrinsics
    from conftest import make_frame

    frame = make_frame(Intrinsics(fx=40.0, fy=40.0, cx=15.5, cy=11.5, width=32, height=24))
    frame = frame.derive(hha=np.zeros((24, 32, 3), np.uint8))
    assert stage.process(frame) is None
    assert counters["nonfinite_output"] == 1


@pytest.mark.slow
def test_requantize_verb_bounds_the_weights_and_writes_a_probe(tmp_path):
    """A full-range QDQ model (quantize_static of the tiny network) -> weights within +-64, a probe that
    passes, labels that agree with the original's unfused graph."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    from training.quantize import weight_range

    make_bundle(tmp_path / "f", width=64, height=53)
    rng = np.random.default_rng(1)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter([{"rgb": rng.normal(size=(1, 3, 53, 64)).astype(np.float32),
                             "depth": rng.random((1, 3, 53, 64)).astype(np.float32)} for _ in range(4)])

        def get_next(self):
            return next(self.it, None)

    (tmp_path / "q").mkdir()
    shutil.copy(tmp_path / "f" / "model.json", tmp_path / "q" / "model.json")
    quantize_static(str(tmp_path / "f" / "model.onnx"), str(tmp_path / "q" / "model.onnx"), Reader(),
                    quant_format=QuantFormat.QDQ, per_channel=True, activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8)
    assert weight_range(onnx.load(str(tmp_path / "q" / "model.onnx"))) == 127
    p = arborseg("requantize", tmp_path / "q", "--out", tmp_path / "r", "--probe", ROOT / "data/demo", check=True)
    report = json.loads(p.stdout)
    assert report["weight_range"]["before"] == 127 and report["weight_range"]["after"] == 64
    assert weight_range(onnx.load(str(tmp_path / "r" / "model.onnx"))) == 64
    assert report["self_test"]["checked_on"]["label_agreement_fused"] >= 0.99
    meta = json.loads((tmp_path / "r" / "model.json").read_text())
    assert meta["self_test"]["probe_source"].endswith("frame 0") and "+-64" in meta["weights_storage"]
    from edge.infer.bundle import load_bundle
    from edge.infer.selftest import feeds, load_probe

    b = load_bundle(tmp_path / "r")
    probe = load_probe(b)
    f = feeds(b, probe["rgb"], probe["depth"])
    before = _session(tmp_path / "q" / "model.onnx", "disabled").run(["logits"], f)[0].argmax(1)[0]
    assert (before == probe["labels"]).mean() >= 0.97
    bad = arborseg("requantize", tmp_path / "f", "--out", tmp_path / "x")
    assert bad.returncode == 2 and "no int8 conv weights" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.parametrize("flags,path", [
    ("fpu sse2 avx avx2 fma", "AVX2 without VNNI"),
    ("fpu avx2 avx512f avx512_vnni", "x86 VNNI"),
    ("fpu avx2 avx_vnni", "x86 VNNI"),
])
def test_cpu_features_name_the_int8_kernel_path(tmp_path, flags, path):
    from edge import cpu

    info = tmp_path / "cpuinfo"
    info.write_text(f"processor\t: 0\nmodel name\t: Test CPU\nflags\t\t: {flags}\n\nprocessor\t: 1\nflags\t: none\n")
    got = cpu.cpu_flags(info)
    assert got == set(flags.split())
    assert path in cpu.int8_kernel_path(got, "x86_64")
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd evtstrm aes asimddp\n")
    assert "dot product" in cpu.int8_kernel_path(cpu.cpu_flags(arm), "aarch64")
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd\n")
    assert cpu.cpu_flags(arm) == {"fp", "asimd", "neon"} and "NEON" in cpu.int8_kernel_path(cpu.cpu_flags(arm), "aarch64")


@pytest.mark.slow
def test_doctor_names_the_cpu_and_the_self_test():
    p = arborseg("doctor", "--set", 'graph.sinks=["null"]', timeout=120)
    out = p.stdout
    assert "OK   cpu: " in out and "INT8 path:" in out
    line = next(l for l in out.splitlines() if l.startswith(("OK   bundle", "WARN bundle")))
    assert "self-test:" in line and "% of the probe's labels match the reference" in line
