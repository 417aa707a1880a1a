"""Model bundle export: a run directory -> model.onnx + model.json (docs/model-bundle.md).

The bundle's contract is deliberately small: inputs "rgb" float32 [1,3,H,W] and (for RGB-D
models) "depth" float32 [1,C,H,W], both already normalised as model.json says; output
"logits" float32 [1,K,H,W]. The edge takes argmax over K.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from edge.infer.bundle import BUNDLE_FORMAT, BUNDLE_VERSION, BundleError, write_model_json

from .models import ScaledInput, count_parameters
from .train import load_model

OPSET = 17


class _RgbOnly(nn.Module):
    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, rgb):
        return self.model(rgb, None)


class _RgbDepth(nn.Module):
    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, rgb, depth):
        return self.model(rgb, depth)


def export_scale(train_size, size) -> float:
    """Scale at which the model runs inside the graph so that it sees its training resolution."""
    tw, th = train_size
    w, h = size
    sw, sh = tw / w, th / h
    if abs(sw - sh) > 0.02 * max(sw, sh):
        raise ValueError(f"--size: {w}x{h} has another aspect ratio than the training size {tw}x{th}; "
                         f"use --keep-scale to run the network at {w}x{h} directly")
    return sh


def wrap(model: nn.Module, meta: dict, scale: float) -> nn.Module:
    m = ScaledInput(model, scale) if scale != 1.0 else model
    return _RgbOnly(m) if meta["inputs"] == ["rgb"] else _RgbDepth(m)


def example_inputs(meta: dict, size, seed: int = 0) -> tuple[torch.Tensor, ...]:
    w, h = size
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randn(1, 3, h, w, generator=g)
    if meta["inputs"] == ["rgb"]:
        return (rgb,)
    return rgb, torch.randn(1, meta["depth_encoding"]["channels"], h, w, generator=g)


def ort_session(path: str | Path, threads: int = 2):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def parity(net: nn.Module, sess, inputs_list: list[tuple[torch.Tensor, ...]], names: list[str]) -> dict:
    """Label agreement and max |logit difference| between torch and onnxruntime."""
    agree = total = 0
    max_diff = 0.0
    with torch.no_grad():
        for inputs in inputs_list:
            ref = net(*inputs).numpy()
            out = sess.run(["logits"], {n: t.numpy() for n, t in zip(names, inputs)})[0]
            agree += int((ref.argmax(1) == out.argmax(1)).sum())
            total += ref.shape[0] * ref.shape[2] * ref.shape[3]
            max_diff = max(max_diff, float(np.abs(ref - out).max()))
    return {"label_agreement": agree / total, "max_abs_logit_diff": max_diff, "frames": len(inputs_list)}


def bench(sess, inputs: dict, repeat: int = 30, warmup: int = 3) -> dict:
    for _ in range(warmup):
        sess.run(None, inputs)
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        sess.run(None, inputs)
        t.append((time.perf_counter_ns() - t0) / 1e6)
    a = np.asarray(t)
    med = float(np.median(a))
    return {"median_ms": med, "p99_ms": float(np.percentile(a, 99)), "fps": 1000 / med, "n": repeat}


def real_inputs(run_meta: dict, cfg_path: Path, size, limit: int, which: str = "test") -> list[tuple]:
    """Normalised frames of the run's own data (parity and calibration on real content).

    ``which``: test or train split. The ``limit`` frames are spread evenly over the split, so
    they cover every species and tree instead of the first tree's first frames.
    """
    from . import config as config_mod
    from .data import SampleConfig, index_frames, prepare, split
    from .dataset import to_tensors
    from .depth_encoding import depth_encoder

    try:
        cfg = config_mod.load(cfg_path)
        refs, readers = index_frames(cfg.data.root)
    except (ValueError, OSError):
        return []
    train, test = split(refs, cfg.split)
    pool = (train if which == "train" else test) or refs
    if limit and len(pool) > limit:
        pool = [pool[i] for i in np.linspace(0, len(pool) - 1, limit).round().astype(int)]
    enc = depth_encoder(cfg.depth_encoding) if cfg.depth_encoding else None
    n = run_meta["normalisation"]
    out = []
    for r in pool[:limit]:
        frame = readers[r.recording].load(r.index).frame
        s = prepare(frame, SampleConfig(size[0], size[1], cfg.data.num_classes), enc, None,
                    np.random.default_rng(0))
        t = to_tensors(s.rgb, s.depth, s.labels, np.asarray(n["rgb_mean"], np.float32),
                       np.asarray(n["rgb_std"], np.float32), n["depth_mean"], n["depth_std"])
        ins = (t["rgb"][None],) if run_meta["inputs"] == ["rgb"] else (t["rgb"][None], t["depth"][None])
        out.append((ins, s.labels))
    return out


def store_weights_fp16(onnx_path: Path) -> int:
    """Store the float32 weights as float16 with a Cast back to float32 in front of each use.

    Halves the file (the bundle ships in the repository); onnxruntime folds the Casts when the
    session is built, so inference still runs in float32 and costs nothing more. Returns the
    number of tensors converted.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model = onnx.load(str(onnx_path))
    g = model.graph
    casts, n = [], 0
    for init in list(g.initializer):
        if init.data_type != TensorProto.FLOAT or len(init.dims) < 2:
            continue  # biases and scalars stay as they are: tiny, and shape-carrying constants must not change
        arr = numpy_helper.to_array(init)
        half = numpy_helper.from_array(arr.astype(np.float16), init.name + "__fp16")
        g.initializer.remove(init)
        g.initializer.append(half)
        casts.append(helper.make_node("Cast", [half.name], [init.name], to=TensorProto.FLOAT, name=init.name + "__cast"))
        n += 1
    for node in reversed(casts):
        g.node.insert(0, node)
    onnx.save(model, str(onnx_path))
    return n


PRECISIONS = ("fp32", "int8")
CALIBRATION_FRAMES = 32


@dataclass
class _Run:
    """A trained run loaded for export: the network wrapped for the bundle's inputs, at its size."""

    model: nn.Module
    meta: dict
    train_size: tuple
    size: tuple
    scale: float
    net: nn.Module
    names: list[str]


def _check_precision(precision: str, fp16_weights: bool) -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"--precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "int8" and fp16_weights:
        raise ValueError("--precision int8 stores int8 weights; --fp16-weights does not apply")


def _load_run(run_dir: Path, size, keep_scale: bool) -> _Run:
    model, meta = load_model(run_dir)
    train_size = tuple(meta["train_size"])
    size = tuple(size) if size else train_size
    scale = 1.0 if keep_scale else export_scale(train_size, size)
    net = wrap(model, meta, scale).eval()
    return _Run(model, meta, train_size, size, scale, net, list(meta["inputs"]))


def _write_fp32_onnx(run: _Run, onnx_path: Path, fp16_weights: bool) -> None:
    """The float32 network as ONNX (its weights stored as float16 with ``fp16_weights``)."""
    with torch.no_grad():
        torch.onnx.export(run.net, example_inputs(run.meta, run.size), str(onnx_path), input_names=run.names,
                          output_names=["logits"], opset_version=OPSET, do_constant_folding=True, dynamo=False)
    if fp16_weights:
        store_weights_fp16(onnx_path)


def _quantize_bundle(run: _Run, run_dir: Path, onnx_path: Path, frames: list, inputs_list: list,
                     precision: str, bench_repeat: int) -> dict:
    """model.int8.onnx beside the float network; with precision int8 it replaces model.onnx, and
    the float network's parity is recorded first."""
    calib = real_inputs(run.meta, run_dir / "config.toml", run.size, CALIBRATION_FRAMES, which="train")
    int8_path = onnx_path.with_name("model.int8.onnx")
    quant = quantize(onnx_path, int8_path, calib, frames, run.names, bench_repeat)
    if precision == "int8":
        quant["parity_fp32_onnx"] = parity(run.net, ort_session(onnx_path), inputs_list, run.names)
        int8_path.replace(onnx_path)
        quant["file"] = onnx_path.name
    return quant


def _input_specs(run: _Run) -> list[dict]:
    meta, (w, h) = run.meta, run.size
    norm = meta["normalisation"]
    c = meta["depth_encoding"]["channels"]
    rgb = {"name": "rgb", "shape": [1, 3, h, w], "dtype": "float32", "layout": "NCHW, RGB order",
           "normalisation": {"scale": 1 / 255, "mean": norm["rgb_mean"], "std": norm["rgb_std"]}}
    if run.names == ["rgb"]:
        return [rgb]
    return [rgb, {"name": "depth", "shape": [1, c, h, w], "dtype": "float32", "layout": "NCHW",
                  "normalisation": {"scale": 1 / 255, "mean": [norm["depth_mean"]] * c,
                                    "std": [norm["depth_std"]] * c}}]


def _bundle_json(run: _Run, par: dict, onnx_path: Path, precision: str, fp16_weights: bool) -> dict:
    """model.json's contents (docs/model-bundle.md), before speed, quantization and self-test."""
    meta, (w, h) = run.meta, run.size
    return {
        "format": BUNDLE_FORMAT,
        "version": BUNDLE_VERSION,
        "architecture": {"arch": meta["spec"]["arch"], "spec": meta["spec"], "parameters": count_parameters(run.model),
                         "schedule": meta["schedule"], "weighting": meta["weighting"],
                         "internal_scale": run.scale},
        "classes": meta["classes"],
        "palette": meta["classes"]["palette"],
        "inputs": _input_specs(run),
        "outputs": [{"name": "logits", "shape": [1, len(meta["classes"]["names"]), h, w], "dtype": "float32"}],
        "input_size": [w, h],
        "train_size": list(run.train_size),
        "depth_encoding": meta["depth_encoding"],
        "noise": meta["noise"],
        "training_data": meta["training_data"],
        "metrics": meta["metrics"],
        "parity": par,
        "source_commit": meta["source_commit"],
        "run": meta["run"],
        "opset": OPSET,
        "precision": precision,
        "weights_storage": ("int8 (static QDQ: per-channel int8 weights within +-64, uint8 activations)" if precision == "int8"
                            else "float16 (cast to float32 at load)" if fp16_weights else "float32"),
        "model_bytes": onnx_path.stat().st_size,
    }


def _write_with_self_test(out_dir: Path, bundle: dict, inputs: tuple) -> None:
    """model.json, then the self-test probe on one frame recorded in it."""
    write_model_json(out_dir, bundle)
    from .quantize import write_self_test

    rgb, depth = probe_images_of(inputs, bundle)
    try:
        bundle["self_test"] = write_self_test(out_dir, rgb, depth)
    except BundleError as exc:
        # a bundle the edge cannot run (a training-only depth encoding) has nothing to self-test
        bundle["self_test"] = {"skipped": str(exc)}
        write_model_json(out_dir, bundle)


def export(run_dir: str | Path, out_dir: str | Path, size=None, keep_scale: bool = False,
           int8: bool = False, bench_repeat: int = 0, parity_frames: int = 4, fp16_weights: bool = False,
           precision: str = "fp32") -> dict:
    """Write the bundle. precision int8: model.onnx is the static-INT8 network (about half the
    size of float16 storage and ~2x faster on a CPU with VNNI); its agreement with torch and
    with the float32 network is in model.json. ``int8`` instead adds model.int8.onnx beside
    a float model, for comparison."""
    _check_precision(precision, fp16_weights)
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    run = _load_run(run_dir, size, keep_scale)
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = out_dir / "model.onnx"
    _write_fp32_onnx(run, onnx_path, fp16_weights)
    quantizing = int8 or precision == "int8"
    frames = real_inputs(run.meta, run_dir / "config.toml", run.size, max(parity_frames, 8 if quantizing else 0))
    inputs_list = [f[0] for f in frames[:parity_frames]] or [example_inputs(run.meta, run.size, s) for s in range(2)]
    quant = _quantize_bundle(run, run_dir, onnx_path, frames, inputs_list, precision, bench_repeat) if quantizing else None
    sess = ort_session(onnx_path)
    bundle = _bundle_json(run, parity(run.net, sess, inputs_list, run.names), onnx_path, precision, fp16_weights)
    if bench_repeat:
        feeds = {n: t.numpy() for n, t in zip(run.names, inputs_list[0])}
        bundle["speed"] = {"onnxruntime_cpu_2_threads": bench(sess, feeds, bench_repeat)}
    if quant is not None:
        bundle["int8" if precision == "fp32" else "quantization"] = quant
    _write_with_self_test(out_dir, bundle, inputs_list[0])
    return bundle


def probe_images_of(inputs: tuple, bundle: dict):
    """The uint8 images behind one pair of normalised input tensors (the inverse of the bundle's
    normalisation), for the bundle's self-test probe."""
    out = []
    for t, spec in zip(inputs, bundle["inputs"]):
        n = spec["normalisation"]
        x = t[0].numpy().transpose(1, 2, 0)
        img = (x * np.asarray(n["std"], np.float32) + np.asarray(n["mean"], np.float32)) / np.float32(n["scale"])
        out.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    return out[0], (out[1] if len(out) > 1 else None)


def full_resolution_head_nodes(onnx_path: Path) -> list[str]:
    """Nodes that stay float32 in the INT8 graph: the fine head (module ``refine``), the logits'
    upsampling and the Add that joins them. At full resolution its tensors have 6-24 channels,
    where the QuantizeLinear / DequantizeLinear pairs cost more than int8 convs save (measured on
    the full-size edge model: 26.0 ms all INT8 vs 22.9 ms with these float32, one thread)."""
    import onnx

    graph = onnx.load(str(onnx_path)).graph
    if not any("/refine/" in n.name for n in graph.node):
        return []
    producer = {o: n for n in graph.node for o in n.output}
    out = [n.name for n in graph.node if "/refine/" in n.name]
    last = producer.get("logits")
    if last is not None and last.op_type == "Add":
        out.append(last.name)
        out += [producer[i].name for i in last.input if i in producer and producer[i].op_type == "Resize"]
    return out


def quantize(fp32_path: Path, int8_path: Path, calibration: list, frames: list, names: list[str],
             bench_repeat: int) -> dict:
    """Static INT8 (QDQ, per-channel weights) calibrated on training frames; accuracy vs fp32 on test frames."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if not calibration or not frames:
        raise ValueError("int8: calibration needs the run's data (data.root in its config.toml) to exist")

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter([{n: t.numpy() for n, t in zip(names, f[0])} for f in calibration])

        def get_next(self):
            return next(self.it, None)

    pre = int8_path.with_name("model.pre.onnx")
    quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
    keep_float = full_resolution_head_nodes(pre)
    quantize_static(str(pre), str(int8_path), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, nodes_to_exclude=keep_float)
    pre.unlink(missing_ok=True)
    # weights within +-64, so that no CPU's kernels saturate (training/quantize.py)
    import onnx

    from .quantize import reduce_weight_range, weight_range

    qmodel = onnx.load(str(int8_path))
    before = weight_range(qmodel)
    counts = reduce_weight_range(qmodel)
    onnx.save(qmodel, str(int8_path))
    s32, s8 = ort_session(fp32_path), ort_session(int8_path)
    acc, preds = {}, {}
    for tag, s in (("fp32", s32), ("int8", s8)):
        ok = n = 0
        preds[tag] = []
        for ins, labels in frames:
            pred = s.run(["logits"], {k: t.numpy() for k, t in zip(names, ins)})[0].argmax(1)[0]
            preds[tag].append(pred)
            valid = labels != 255
            ok += int((pred[valid] == labels[valid]).sum())
            n += int(valid.sum())
        acc[tag] = ok / n if n else None
    same = sum(int((a == b).sum()) for a, b in zip(preds["fp32"], preds["int8"]))
    total = sum(a.size for a in preds["fp32"])
    out = {"file": int8_path.name, "calibration_frames": len(calibration), "calibration_split": "train",
           "float32_nodes": len(keep_float),
           "compared_on": f"{len(frames)} test frames", "pixel_accuracy": acc,
           "accuracy_delta": (acc["int8"] - acc["fp32"]) if n else None,
           "label_agreement_with_fp32": same / total if total else None,
           "weight_range": {"before": before, "after": weight_range(qmodel), "weights": counts["weights"],
                            "biases": counts["biases"]}}
    if bench_repeat:
        feeds = {k: t.numpy() for k, t in zip(names, frames[0][0])}
        out["speed_fp32"] = bench(s32, feeds, bench_repeat)
        out["speed_int8"] = bench(s8, feeds, bench_repeat)
        out["speedup"] = out["speed_fp32"]["median_ms"] / out["speed_int8"]["median_ms"]
    return out


#: what model.json keeps of an evaluation recorded under a name of its own (beside the main one)
SUMMARY_KEYS = ("data", "noise", "images", "total_accuracy_tree", "miou", "recall")


def record_evaluation(bundle_dir: Path, report: dict, command: str, name: str = "test") -> None:
    """Write an evaluation report of the bundle's own network into its model.json (atomically).
    ``name`` "test": the report is the bundle's evaluation (the summaries recorded under other
    names stay beside it); any other name: a summary of it under evaluation[name]."""
    from edge.cpu import describe

    mj = bundle_dir / "model.json"
    try:
        meta = json.loads(mj.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{mj}: cannot read the bundle's model.json ({exc})") from None
    old = meta.get("evaluation") if isinstance(meta.get("evaluation"), dict) else {}
    if name == "test":
        kept = {k: v for k, v in old.items() if isinstance(v, dict) and "total_accuracy_tree" in v}
        # the data scored is the held-out test split, all of whose frames a bundle's evaluation reads
        meta["evaluation"] = dict(report, command=command, cpu=describe(), **kept, split="test")
    else:
        summary = {k: report[k] for k in SUMMARY_KEYS if k in report}
        summary["merged_4class_total"] = report.get("merged_4class", {}).get("total_accuracy_tree")
        meta["evaluation"] = dict(old, **{name: dict(summary, command=command, cpu=describe())})
    write_model_json(bundle_dir, meta)
