"""The paper's HHA-net: four full-resolution convolutions, no pooling.

8 -> 16 -> 32 -> 64 filters with kernels 24 -> 12 -> 6 -> 3; the large early kernels give
the receptive field that pooling would otherwise give. 'Same' padding for even kernels is
asymmetric (k-1 split as floor/ceil); it is spelled out with an explicit pad so the ONNX
export is plain Pad + Conv.
"""
from __future__ import annotations

from torch import nn

FILTERS = (8, 16, 32, 64)
KERNELS = (24, 12, 6, 3)


def same_pad(k: int) -> nn.ZeroPad2d:
    lo, hi = (k - 1) // 2, k // 2
    return nn.ZeroPad2d((lo, hi, lo, hi))


class HHANet(nn.Module):
    def __init__(self, in_channels: int = 3, filters=FILTERS, kernels=KERNELS) -> None:
        super().__init__()
        layers = []
        cin = in_channels
        for c, k in zip(filters, kernels):
            layers += [same_pad(k), nn.Conv2d(cin, c, k, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
            cin = c
        self.body = nn.Sequential(*layers)
        self.out_channels = cin

    def forward(self, x):
        return self.body(x)
