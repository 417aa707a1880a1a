"""Inference cost of the architectures: params, GMACs and onnxruntime CPU latency.

    python -m training.bench [--size 512x424] [--threads 2] [--repeat 30] [--arch edge_lite ...]

Prints one JSON object per line with name, median_ms, p99_ms, fps, params, gmacs. Weights are
random (speed does not depend on them). The machine is shared: compare figures from one
invocation only, and look at load_1min.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile

from edge.sizes import parse_size


def conv_macs(model, inputs) -> int:
    import torch

    total = [0]

    def hook(m, inp, out):
        kh, kw = m.kernel_size
        total[0] += out.numel() // out.shape[0] * (m.in_channels // m.groups) * kh * kw

    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    with torch.no_grad():
        model(*inputs)
    for h in hs:
        h.remove()
    return total[0]


def main(argv=None) -> int:
    import torch

    from .export import _RgbDepth, _RgbOnly, bench, ort_session
    from .models import DEFAULT_DEPTH_CHANNELS, ModelSpec, ScaledInput, build, count_parameters

    p = argparse.ArgumentParser(prog="python -m training.bench")
    p.add_argument("--size", default="512x424")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeat", type=int, default=30)
    p.add_argument("--arch", nargs="*", default=["edge_lite@0.5", "edge_lite", "rgb_hha@0.5", "rgb_hha"],
                   help="ARCH[@SCALE]: SCALE = the factor the graph resizes the input by")
    p.add_argument("--width-mult", type=float, default=1.0)
    a = p.parse_args(argv)
    w, h = parse_size(a.size)
    for item in a.arch:
        arch, _, sc = item.partition("@")
        scale = float(sc) if sc else 1.0
        spec = ModelSpec(arch, 6, DEFAULT_DEPTH_CHANNELS[arch], a.width_mult, pretrained=False)
        model = build(spec).eval()
        net = ScaledInput(model, scale) if scale != 1 else model
        wrapped = (_RgbOnly(net) if arch == "rgb" else _RgbDepth(net)).eval()
        ins = (torch.randn(1, 3, h, w),) + (() if arch == "rgb" else (torch.randn(1, max(1, spec.depth_channels), h, w),))
        macs = conv_macs(wrapped, ins)
        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "m.onnx")
            names = ["rgb"] if arch == "rgb" else ["rgb", "depth"]
            torch.onnx.export(wrapped, ins, path, input_names=names, output_names=["logits"], opset_version=17,
                              dynamo=False)
            sess = ort_session(path, a.threads)
            res = bench(sess, {n: t.numpy() for n, t in zip(names, ins)}, a.repeat)
        print(json.dumps({"name": f"onnxruntime-{item}", "size": a.size, "threads": a.threads, **res,
                          "params": count_parameters(model), "gmacs": macs / 1e9,
                          "load_1min": os.getloadavg()[0]}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
