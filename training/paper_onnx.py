"""The paper's network (SegNet-VGG16-BN RGB net + HHA-net, late fusion) as ONNX, for timing only.

    python -m training.paper_onnx OUT.onnx [--size 512x424]

Weights are ImageNet-free and random: the figure of interest is the cost per frame, which
`arborseg bench pipeline --baseline-onnx OUT.onnx` measures next to our edge model.
"""
from __future__ import annotations

import argparse

from edge.sizes import parse_size


def main(argv=None) -> int:
    import torch

    from .models import ModelSpec, build

    p = argparse.ArgumentParser(prog="python -m training.paper_onnx", description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--size", default="512x424", help="input size WxH (default 512x424)")
    a = p.parse_args(argv)
    w, h = parse_size(a.size)
    net = build(ModelSpec(arch="rgb_hha", num_classes=6, depth_channels=3, pretrained=False)).eval()
    ins = (torch.zeros(1, 3, h, w), torch.zeros(1, 3, h, w))
    with torch.no_grad():
        torch.onnx.export(net, ins, a.out, input_names=["rgb", "depth"], output_names=["logits"], opset_version=17,
                          do_constant_folding=True, dynamo=False)
    print(a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
