"""SegNet with a VGG16-BN encoder and mask-based unpooling.

Unpooling with MaxUnpool2d does not export with the TorchScript ONNX exporter and uses
MaxPool's Indices output, which TensorRT lacks. The mask form needs only MaxPool, nearest
Resize, Equal and Mul: the encoder remembers where each window's maximum was
(x == nearest_up(maxpool(x))), the decoder multiplies its nearest-upsampled map by that
mask. Tied maxima keep every tied position (MaxUnpool keeps one); that is harmless.

Any input size works: the input is padded (bottom/right, zeros) to a multiple of 32 so
every 2x2 pool sees whole windows, and the output is cropped back.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# VGG16 conv widths per block (5 blocks, 2-2-3-3-3 convs)
VGG16_BLOCKS = ((64, 64), (128, 128), (256, 256, 256), (512, 512, 512), (512, 512, 512))


def conv_bn_relu(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


def pad_to_multiple(x: torch.Tensor, multiple: int) -> tuple[torch.Tensor, int, int]:
    h, w = int(x.shape[-2]), int(x.shape[-1])  # python ints: a static Pad in the ONNX graph
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph))
    return x, h, w


def mask_pool(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """2x2 max pool and the mask of the positions that held each window's maximum."""
    pooled = F.max_pool2d(x, 2)
    mask = (x == F.interpolate(pooled, scale_factor=2.0, mode="nearest")).to(x.dtype)
    return pooled, mask


def mask_unpool(y: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return F.interpolate(y, scale_factor=2.0, mode="nearest") * mask


def scaled(widths, width_mult: float):
    return tuple(tuple(max(4, int(round(c * width_mult))) for c in block) for block in widths)


class SegNetFeatures(nn.Module):
    """Encoder-decoder; ``forward`` returns the last decoder features (``out_channels`` wide)."""

    def __init__(self, in_channels: int = 3, width_mult: float = 1.0) -> None:
        super().__init__()
        blocks = scaled(VGG16_BLOCKS, width_mult)
        self.encoder = nn.ModuleList()
        cin = in_channels
        for block in blocks:
            layers = []
            for c in block:
                layers.append(conv_bn_relu(cin, c))
                cin = c
            self.encoder.append(nn.Sequential(*layers))
        # decoder mirrors the encoder: block i maps widths back towards block i-1's width
        self.decoder = nn.ModuleList()
        for i in reversed(range(len(blocks))):
            block = blocks[i]
            out_last = blocks[i - 1][-1] if i > 0 else block[0]
            layers = [conv_bn_relu(block[-1], block[-1]) for _ in range(len(block) - 1)]
            layers.append(conv_bn_relu(block[-1], out_last))
            self.decoder.append(nn.Sequential(*layers))
        self.out_channels = blocks[0][0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x, h, w = pad_to_multiple(x, 2 ** len(self.encoder))
        masks = []
        for block in self.encoder:
            x, m = mask_pool(block(x))
            masks.append(m)
        for block, m in zip(self.decoder, reversed(masks)):
            x = block(mask_unpool(x, m))
        return x[..., :h, :w]

    def encoder_parameters(self):
        return self.encoder.parameters()
