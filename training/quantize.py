"""INT8 graphs that compute the same on every onnxruntime CPU kernel path.

onnxruntime's fused uint8 x int8 convolution on x86 without VNNI multiplies pairs of
activation and weight bytes into a 16-bit sum with saturation (pmaddubsw): with 8-bit
weights, 255 * 127 * 2 overflows it and the network's output drifts. Weights kept within
+-64 (onnxruntime's ``reduce_range``) cannot overflow: 255 * 64 * 2 = 32,640 < 32,767.
VNNI (AVX512-VNNI, AVX-VNNI) and ARM's dot-product kernels accumulate in 32 bits and are
exact either way.

Pure graph rewrites of a static QDQ model (ONNX in, ONNX out), with no calibration data:
- :func:`reduce_weight_range` requantizes every per-channel int8 weight to [-64, 64] from its
  own dequantized values, and each bias to the new input x weight scale; activations keep
  their calibrated scales;
- :func:`float_graph` folds the weights back to float32 and drops the activations' Q/DQ pairs:
  the float network the INT8 graph approximates.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

#: symmetric int8 weight range that no pmaddubsw pair sum can overflow
REDUCED_WEIGHT_MAX = 64


def _maps(graph):
    inits = {i.name: i for i in graph.initializer}
    producer = {o: n for n in graph.node for o in n.output}
    consumers: dict[str, list] = {}
    for n in graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    return inits, producer, consumers


def _weight_dq(node, inits) -> bool:
    """A DequantizeLinear of an int8 initializer with more than one dimension (a conv weight)."""
    from onnx import TensorProto

    if node.op_type != "DequantizeLinear" or node.input[0] not in inits:
        return False
    t = inits[node.input[0]]
    return t.data_type == TensorProto.INT8 and len(t.dims) >= 2


def _axis(node) -> int:
    return next((a.i for a in node.attribute if a.name == "axis"), 1)


def _set(inits, name: str, arr: np.ndarray) -> None:
    from onnx import numpy_helper

    inits[name].CopyFrom(numpy_helper.from_array(arr, name))


def reduce_weight_range(model, qmax: int = REDUCED_WEIGHT_MAX) -> dict:
    """Requantize the conv weights of a QDQ model to [-qmax, qmax] in place; returns counts.

    For each conv whose weight comes from a DequantizeLinear of an int8 initializer: the float
    weight w = q * s is requantized per output channel with s' = max|w| / qmax; the conv's
    int32 bias (if any) is requantized with s_x * s' from its own float value, s_x being the
    scale of the conv's input activation.
    """
    from onnx import numpy_helper

    g = model.graph
    inits, producer, _ = _maps(g)
    done = biases = 0
    for conv in g.node:
        if conv.op_type != "Conv" or len(conv.input) < 2:
            continue
        wdq = producer.get(conv.input[1])
        if wdq is None or not _weight_dq(wdq, inits):
            continue
        q = numpy_helper.to_array(inits[wdq.input[0]]).astype(np.float64)
        s = numpy_helper.to_array(inits[wdq.input[1]]).astype(np.float64)
        zp = numpy_helper.to_array(inits[wdq.input[2]]) if len(wdq.input) > 2 else np.zeros_like(s)
        if np.any(zp != 0):
            raise ValueError(f"{wdq.name}: asymmetric weight quantization (zero point != 0) is not supported")
        axis = _axis(wdq)
        shape = [1] * q.ndim
        shape[axis] = -1
        w = q * s.reshape(shape) if s.ndim else q * s
        amax = np.abs(w).max(axis=tuple(i for i in range(w.ndim) if i != axis)) if s.ndim else np.abs(w).max()
        s_new = np.where(amax > 0, amax / qmax, 1.0)
        q_new = np.clip(np.rint(w / s_new.reshape(shape) if s.ndim else w / s_new), -qmax, qmax).astype(np.int8)
        _set(inits, wdq.input[0], q_new)
        _set(inits, wdq.input[1], s_new.astype(np.float32))
        done += 1
        if len(conv.input) > 2 and conv.input[2]:
            bdq = producer.get(conv.input[2])
            xdq = producer.get(conv.input[0])
            if bdq is None or bdq.op_type != "DequantizeLinear" or bdq.input[0] not in inits:
                continue
            if xdq is None or xdq.op_type != "DequantizeLinear" or xdq.input[1] not in inits:
                raise ValueError(f"{conv.name}: a quantized bias needs a dequantized input to take its scale from")
            qb = numpy_helper.to_array(inits[bdq.input[0]]).astype(np.float64)
            sb = numpy_helper.to_array(inits[bdq.input[1]]).astype(np.float64)
            sx = float(numpy_helper.to_array(inits[xdq.input[1]]))
            b = qb * sb
            sb_new = (sx * s_new).astype(np.float32)
            qb_new = np.clip(np.rint(b / sb_new.astype(np.float64)), -2**31, 2**31 - 1).astype(np.int32)
            # the bias tensors may be shared with nothing else; write them in place
            _set(inits, bdq.input[0], qb_new)
            _set(inits, bdq.input[1], sb_new)
            biases += 1
    return {"weights": done, "biases": biases, "qmax": qmax}


def weight_range(model) -> int:
    """The largest |q| of any int8 conv weight (127 = full range; <= 64 cannot saturate)."""
    from onnx import numpy_helper

    inits, _, _ = _maps(model.graph)
    worst = 0
    for n in model.graph.node:
        if _weight_dq(n, inits):
            worst = max(worst, int(np.abs(numpy_helper.to_array(inits[n.input[0]]).astype(np.int32)).max()))
    return worst


def float_graph(model):
    """A float32 copy of a QDQ model: weights dequantized, each activation Q/DQ pair replaced by
    a Clip to the range the pair can represent.

    The Clip matters: the quantizer drops the ReLU6 after a conv and lets the activation's
    [0, 255] uint8 range do the clamping, so a bare removal would unclamp those activations.
    """
    import copy

    from onnx import helper, numpy_helper

    m = copy.deepcopy(model)
    g = m.graph
    inits, _, consumers = _maps(g)
    out_nodes = []
    for n in g.node:
        if n.op_type == "DequantizeLinear" and n.input[0] in inits:
            q = numpy_helper.to_array(inits[n.input[0]]).astype(np.float64)
            s = numpy_helper.to_array(inits[n.input[1]]).astype(np.float64)
            zp = numpy_helper.to_array(inits[n.input[2]]).astype(np.float64) if len(n.input) > 2 else 0.0
            if np.ndim(s):
                shape = [1] * q.ndim
                shape[_axis(n)] = -1
                s, zp = s.reshape(shape), np.reshape(zp, shape) if np.ndim(zp) else zp
            g.initializer.append(numpy_helper.from_array(((q - zp) * s).astype(np.float32), n.output[0]))
        elif n.op_type == "QuantizeLinear":
            s = float(numpy_helper.to_array(inits[n.input[1]]))
            zp_t = inits[n.input[2]]
            zp = float(numpy_helper.to_array(zp_t))
            info = np.iinfo(numpy_helper.to_array(zp_t).dtype)
            lo, hi = (info.min - zp) * s, (info.max - zp) * s
            dqs = consumers.get(n.output[0], [])
            if not dqs or any(d.op_type != "DequantizeLinear" for d in dqs):
                raise ValueError(f"{n.name}: a QuantizeLinear whose output is read by more than DequantizeLinear")
            for k, dq in enumerate(dqs):
                names = [f"{dq.name}__min", f"{dq.name}__max"]
                g.initializer.extend([numpy_helper.from_array(np.float32(lo), names[0]),
                                      numpy_helper.from_array(np.float32(hi), names[1])])
                out_nodes.append(helper.make_node("Clip", [n.input[0], *names], [dq.output[0]], name=f"{dq.name}__clip"))
        elif n.op_type == "DequantizeLinear":
            continue  # the Clip made for its QuantizeLinear writes its output
        else:
            out_nodes.append(n)
    del g.node[:]
    g.node.extend(out_nodes)
    used = {i for n in g.node for i in n.input}
    keep_init = [i for i in g.initializer if i.name in used]
    del g.initializer[:]
    g.initializer.extend(keep_init)
    return m


# -- bundles -----------------------------------------------------------------------------------
def probe_images(bundle_dir: str | Path, recording: str | Path, index: int = 0):
    """The uint8 RGB image and depth encoding of one recorded frame at the network's input size,
    made by the edge graph's own cleanup and hha stages with the bundle's encoding."""
    import cv2

    from edge.infer.bundle import load_bundle
    from edge.recording import RecordingReader
    from edge.stage import StageContext
    from edge.stages.cleanup import CleanupConfig, CleanupStage
    from edge.stages.hha import HhaConfig, HhaStage

    b = load_bundle(bundle_dir)
    reader = RecordingReader(recording)
    if not 0 <= index < len(reader):
        raise ValueError(f"--probe-frame: {recording} holds {len(reader)} frames, got index {index}")
    frame = reader.load(index).frame
    stages = [CleanupStage(CleanupConfig()), HhaStage(HhaConfig(bundle=str(b.path), resolution="model"))]
    for s in stages:
        s.open(StageContext(type(s).__name__))
        frame = s.process(frame)
    rgb = frame.rgb
    if rgb.shape[:2] != (b.height, b.width):
        rgb = cv2.resize(rgb, (b.width, b.height), interpolation=cv2.INTER_AREA)
    depth = None
    if b.depth is not None:
        depth = frame.hha
        if depth.shape[:2] != (b.height, b.width):
            depth = cv2.resize(depth, (b.width, b.height), interpolation=cv2.INTER_NEAREST)
    return rgb, depth


def write_self_test(bundle_dir: str | Path, rgb, depth, source: str | None = None) -> dict:
    """probe.npz and model.json's ``self_test`` entry, with the probe's result on this machine
    (``source``: where the probe input came from, recorded beside it)."""
    from edge import cpu
    from edge.infer.bundle import load_bundle, write_model_json
    from edge.infer.selftest import make_probe, run_probe
    from edge.infer.session import create_session

    b = load_bundle(bundle_dir)
    entry = make_probe(b, rgb, depth)
    sess, _ = create_session(b.onnx_path, ["CPUExecutionProvider"], threads=1)
    entry["checked_on"] = {"cpu": cpu.describe(), "label_agreement_fused": run_probe(b, sess).agreement}
    if source is not None:
        entry["probe_source"] = source
    write_model_json(b.path, dict(b.meta, self_test=entry))
    return entry


def requantize_bundle(src: str | Path, out: str | Path, probe_recording: str | Path, probe_frame: int = 0) -> dict:
    """Copy a QDQ INT8 bundle to ``out`` with its weights within +-64 (reduce_weight_range), and
    give it a self-test probe; returns what changed (also written into model.json)."""
    import shutil

    import onnx

    from edge.infer.bundle import load_bundle, read_model_json, write_model_json

    src, out = Path(src), Path(out)
    b = load_bundle(src)
    model = onnx.load(str(b.onnx_path))
    before = weight_range(model)
    if before == 0:
        raise ValueError(f"{b.onnx_path}: no int8 conv weights (not a static QDQ INT8 model)")
    if out.resolve() != src.resolve():
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src / "model.json", out / "model.json")
    counts = reduce_weight_range(model)
    onnx.save(model, str(out / b.onnx_path.name))
    meta = read_model_json(out)
    meta["weights_storage"] = (f"int8 (static QDQ: per-channel int8 weights within +-{REDUCED_WEIGHT_MAX}, "
                               "uint8 activations)")
    meta["model_bytes"] = (out / b.onnx_path.name).stat().st_size
    q = meta.setdefault("quantization", {})
    q["weight_range"] = {"before": before, "after": weight_range(model), "weights": counts["weights"],
                         "biases": counts["biases"],
                         "why": "pmaddubsw on x86 without VNNI saturates 16-bit pair sums beyond +-64 weights"}
    write_model_json(out, meta)
    rgb, depth = probe_images(out, probe_recording, probe_frame)
    entry = write_self_test(out, rgb, depth, source=f"{probe_recording} frame {probe_frame}")
    return {"weight_range": q["weight_range"], "self_test": entry}
