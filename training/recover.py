"""A trainable torch model from a shipped bundle's ONNX graph.

A bundle keeps no checkpoint, only its network: each conv's weight (int8 with a scale, or
float) with the following BatchNorm folded in. Recovery builds the bundle's architecture
in torch and puts every conv's dequantized weight and bias back, each BatchNorm set to
the identity on the conv's bias (running mean 0, variance 1 - eps, so eval-mode BN adds
the bias and nothing else). The result predicts what the bundle's unfused graph predicts,
and a new model can start from it (``model.init_from``) when the run that made the bundle
is gone. Train such a model with ``schedule.freeze_bn = true``: batch statistics would
replace the identity BatchNorms.

Which ONNX conv belongs to which torch module: the exporter names nodes by module scope,
but drops the scopes of modules entered through a method other than ``forward``, so names
alone are ambiguous. The same architecture is exported once more with a marker in each
conv's first weight (its module's index) and identity BatchNorms; that export's node
names then map to modules exactly.
"""
from __future__ import annotations

import io
import json
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from edge.atomic import atomic_write

from . import models

MARKER_BASE = 1000.0


def _dequantized(graph) -> dict[str, np.ndarray]:
    """Every constant tensor of the graph by name: initializers, and the outputs of
    DequantizeLinear nodes whose inputs are initializers."""
    from onnx import numpy_helper

    values = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for n in graph.node:
        if n.op_type != "DequantizeLinear" or n.input[0] not in values:
            continue
        q = values[n.input[0]].astype(np.float64)
        s = values[n.input[1]].astype(np.float64)
        zp = values[n.input[2]].astype(np.float64) if len(n.input) > 2 and n.input[2] else 0.0
        if np.ndim(s):
            axis = next((a.i for a in n.attribute if a.name == "axis"), 1)
            shape = [1] * q.ndim
            shape[axis] = -1
            s = s.reshape(shape)
            zp = np.reshape(zp, shape) if np.ndim(zp) else zp
        values[n.output[0]] = ((q - zp) * s).astype(np.float32)
    return values


def _conv_tensors(onnx_path: Path) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    import onnx

    graph = onnx.load(str(onnx_path)).graph
    values = _dequantized(graph)
    out = {}
    for n in graph.node:
        if n.op_type != "Conv":
            continue
        if n.input[1] not in values:
            raise ValueError(f"{onnx_path}: conv {n.name} has a weight that is not a constant")
        bias = values.get(n.input[2]) if len(n.input) > 2 and n.input[2] else None
        out[n.name] = (values[n.input[1]], bias)
    return out


def _bn_after(model: nn.Module, example) -> dict[str, nn.BatchNorm2d | None]:
    """For each conv module (by qualified name) the BatchNorm that reads its output, if any."""
    names = {m: k for k, m in model.named_modules()}
    calls: list[tuple[nn.Module, torch.Tensor, torch.Tensor]] = []
    hooks = [m.register_forward_hook(lambda m, i, o: calls.append((m, i[0], o)))
             for m in model.modules() if isinstance(m, (nn.Conv2d, nn.BatchNorm2d))]
    try:
        with torch.no_grad():
            model(*example)
    finally:
        for h in hooks:
            h.remove()
    after: dict[str, nn.BatchNorm2d | None] = {}
    for k, (m, _, out) in enumerate(calls):
        if not isinstance(m, nn.Conv2d):
            continue
        nxt = calls[k + 1] if k + 1 < len(calls) else None
        bn = nxt[0] if nxt is not None and isinstance(nxt[0], nn.BatchNorm2d) and nxt[1] is out else None
        after[names[m]] = bn
    return after


def _identity_bn(bn: nn.BatchNorm2d, bias: torch.Tensor | None) -> None:
    with torch.no_grad():
        bn.weight.fill_(1.0)
        bn.bias.copy_(bias if bias is not None else torch.zeros_like(bn.bias))
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - bn.eps)


def _marker_export(model: nn.Module, meta: dict, size, convs: dict[str, nn.Conv2d], bn_after) -> dict[str, str]:
    """ONNX node name -> conv module name, from an export with a marker in every conv."""
    from .export import OPSET, example_inputs, wrap

    order = list(convs)
    with torch.no_grad():
        for k, name in enumerate(order):
            conv = convs[name]
            conv.weight.zero_()
            conv.weight.view(-1)[0] = MARKER_BASE + k
            if conv.bias is not None:
                conv.bias.zero_()
            if bn_after[name] is not None:
                _identity_bn(bn_after[name], None)
    net = wrap(model, meta, 1.0).eval()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "marker.onnx"
        with torch.no_grad():
            torch.onnx.export(net, example_inputs(meta, size), str(path), input_names=list(meta["inputs"]),
                              output_names=["logits"], opset_version=OPSET, do_constant_folding=True, dynamo=False)
        tensors = _conv_tensors(path)
    mapping = {}
    for node, (w, _) in tensors.items():
        k = int(round(float(w.reshape(-1)[0]) - MARKER_BASE))
        if not 0 <= k < len(order) or np.count_nonzero(w) != 1:
            raise ValueError(f"recover: the marker export's conv {node} carries no single marker")
        mapping[node] = order[k]
    if sorted(mapping.values()) != sorted(order):
        raise ValueError("recover: the marker export does not hold every conv of the model once")
    return mapping


def model_from_bundle(bundle_dir: str | Path) -> tuple[nn.Module, dict]:
    """(the bundle's network as a torch model in eval mode, its model.json)."""
    bundle_dir = Path(bundle_dir)
    meta_path = bundle_dir / "model.json"
    try:
        bundle = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{meta_path}: no such file (a bundle folder holds model.json and model.onnx)") from None
    spec_d = (bundle.get("architecture") or {}).get("spec")
    if not isinstance(spec_d, dict):
        raise ValueError(f"{meta_path}: architecture.spec missing: the bundle does not say how to rebuild its network")
    spec = models.ModelSpec(**{**spec_d, "pretrained": False})
    if (bundle.get("architecture") or {}).get("internal_scale", 1.0) != 1.0:
        raise ValueError(f"{meta_path}: the network runs at internal_scale "
                         f"{bundle['architecture']['internal_scale']}: recover a bundle exported at its training size")
    model = models.build(spec).eval()
    w, h = bundle["input_size"]
    meta = {"inputs": [i["name"] for i in bundle["inputs"]],
            "depth_encoding": bundle.get("depth_encoding") or {"channels": spec.depth_channels}}
    example = tuple(torch.zeros(1, i["shape"][1], h, w) for i in bundle["inputs"])
    convs = {k: m for k, m in model.named_modules() if isinstance(m, nn.Conv2d)}
    bn_after = _bn_after(model, example)
    mapping = _marker_export(model, meta, (w, h), convs, bn_after)
    shipped = _conv_tensors(bundle_dir / "model.onnx")
    missing = sorted(set(mapping) - set(shipped))
    if missing:
        raise ValueError(f"{bundle_dir / 'model.onnx'}: {len(missing)} convs of the architecture are not in the "
                         f"graph ({', '.join(missing[:3])} ...): model.json describes another network")
    with torch.no_grad():
        for node, name in mapping.items():
            weight, bias = shipped[node]
            conv = convs[name]
            if tuple(weight.shape) != tuple(conv.weight.shape):
                raise ValueError(f"{bundle_dir / 'model.onnx'}: {node} has weight shape {weight.shape}, "
                                 f"the architecture's {name} {tuple(conv.weight.shape)}")
            conv.weight.copy_(torch.from_numpy(np.array(weight)))
            b = torch.from_numpy(np.array(bias)) if bias is not None else None
            if bn_after[name] is not None:
                _identity_bn(bn_after[name], b)
            elif conv.bias is not None:
                conv.bias.copy_(b if b is not None else torch.zeros_like(conv.bias))
            elif b is not None and np.any(bias != 0):
                raise ValueError(f"{bundle_dir / 'model.onnx'}: {node} has a bias that {name} cannot hold")
    return model.eval(), bundle


def write_init(bundle_dir: str | Path, out: str | Path) -> dict:
    """Write the recovered model as a state file for ``model.init_from``; returns a summary."""
    model, bundle = model_from_bundle(bundle_dir)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save({"model": model.state_dict(), "meta": {"spec": bundle["architecture"]["spec"],
                                                      "recovered_from": str(bundle_dir)}}, buf)
    atomic_write(out, buf.getvalue())
    return {"out": str(out), "tensors": len(model.state_dict()), "parameters": models.count_parameters(model),
            "spec": bundle["architecture"]["spec"]}
