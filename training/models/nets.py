"""The networks of the paper and the edge model, built from feature branches.

Every model is called as ``model(rgb, depth)`` (depth ignored by RGB-only models) and
returns logits at the input size. A *branch* maps an image to a feature map; a
``BranchNet`` puts a 1x1 classifier on one branch (the RGB net, the HHA-net alone, the
early-fusion net); ``LateFusion`` concatenates two branches' features, applies one 3x3
conv and the classifier (the paper's Fig. 4). The asynchronous schedule trains two
BranchNets and then copies their branches into a LateFusion.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .pooling import block_mean


def _upsample_to(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    if x.shape[-2:] == ref.shape[-2:]:
        return x
    size = [int(s) for s in ref.shape[-2:]]  # static sizes: a plain Resize in the ONNX graph
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def branch_encoder_parameters(branch: nn.Module):
    """Parameters of a branch's pretrained-able encoder (empty for the HHA-net, which has none)."""
    fn = getattr(branch, "encoder_parameters", None)
    return list(fn()) if fn else []


class BranchNet(nn.Module):
    """One branch + 1x1 classifier. ``input`` says which tensor it reads: rgb, depth or rgbd."""

    def __init__(self, branch: nn.Module, num_classes: int, input: str) -> None:
        super().__init__()
        if input not in ("rgb", "depth", "rgbd"):
            raise ValueError(f"input: expected rgb, depth or rgbd, got {input!r}")
        self.branch = branch
        self.input = input
        self.classifier = nn.Conv2d(branch.out_channels, num_classes, 1)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor | None = None) -> torch.Tensor:
        if self.input == "rgb":
            x = rgb
        elif self.input == "depth":
            x = depth
        else:
            x = torch.cat([rgb, depth], dim=1)
        return _upsample_to(self.classifier(self.branch(x)), x)

    def lr_groups(self) -> dict[str, list]:
        enc = branch_encoder_parameters(self.branch)
        ids = {id(p) for p in enc}
        return {"encoder": enc, "rest": [p for p in self.parameters() if id(p) not in ids]}


class LateFusion(nn.Module):
    """Two branches, one fusion conv (``fusion_kernel`` 3 as in the paper, or 1: on the edge
    model's 128 channels at stride 4 the 3x3 is a sixth of the network's compute), the
    classifier. ``rgb_scale`` < 1 runs the RGB branch on the image average-pooled by 1/scale
    (a full-resolution head, FineLateFusion, brings the detail back)."""

    def __init__(self, rgb_branch: nn.Module, depth_branch: nn.Module, num_classes: int,
                 fusion_channels: int = 64, fusion_kernel: int = 3, rgb_scale: float = 1.0) -> None:
        super().__init__()
        if fusion_kernel not in (1, 3):
            raise ValueError(f"fusion_kernel: expected 1 or 3, got {fusion_kernel}")
        if rgb_scale not in (1.0, 0.5):
            raise ValueError(f"rgb_scale: expected 1.0 or 0.5, got {rgb_scale}")
        self.rgb_branch = rgb_branch
        self.depth_branch = depth_branch
        self.rgb_pool = int(round(1 / rgb_scale))
        cin = rgb_branch.out_channels + depth_branch.out_channels
        self.fusion = nn.Sequential(nn.Conv2d(cin, fusion_channels, fusion_kernel, padding=fusion_kernel // 2,
                                              bias=False),
                                    nn.BatchNorm2d(fusion_channels), nn.ReLU(inplace=True))
        self.classifier = nn.Conv2d(fusion_channels, num_classes, 1)

    def rgb_input(self, rgb: torch.Tensor) -> torch.Tensor:
        """The image the RGB branch reads: block-averaged when rgb_scale < 1."""
        return block_mean(rgb, self.rgb_pool) if self.rgb_pool > 1 else rgb

    def fused(self, rgb_features: torch.Tensor, depth: torch.Tensor | None) -> torch.Tensor:
        """The fusion conv's output: RGB features concatenated with the depth branch's at their size."""
        if depth is None:
            raise ValueError("late fusion needs a depth input")
        fd = _upsample_to(self.depth_branch(depth), rgb_features)
        return self.fusion(torch.cat([rgb_features, fd], dim=1))

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor | None = None) -> torch.Tensor:
        return _upsample_to(self.classifier(self.fused(self.rgb_branch(self.rgb_input(rgb)), depth)), rgb)

    def lr_groups(self) -> dict[str, list]:
        """The asynchronous schedule's three groups: depth branch, RGB encoder, the rest."""
        depth = list(self.depth_branch.parameters())
        enc = branch_encoder_parameters(self.rgb_branch)
        taken = {id(p) for p in depth + enc}
        return {"depth": depth, "rgb_encoder": enc, "rest": [p for p in self.parameters() if id(p) not in taken]}


def _dw_block(cin: int, cout: int) -> nn.Sequential:
    """Depthwise 3x3 + pointwise + BN + ReLU: the cheapest 3x3 context at high resolution."""
    return nn.Sequential(nn.Conv2d(cin, cin, 3, padding=1, groups=cin, bias=False),
                         nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class FineRefinement(nn.Module):
    """Stride 4 -> 2 -> 1: brings fused features back to the input's resolution with the RGB
    encoder's stride-2 features and the image itself as skips, and returns a correction to
    the stride-4 classifier's upsampled logits (or, with ``residual`` off in FineLateFusion, the
    logits themselves).

    Why: at 256x212 most twig pixels and the crown's gaps are under a 4x4 block, and
    `arborseg ceiling` puts the best total accuracy of any stride-4 output at 0.83 (6 classes)
    on the sim test set. The last conv starts at zero, so a model that gains the head
    predicts exactly what it did before and fine-tuning starts from its accuracy.
    """

    def __init__(self, fused_channels: int, stride2_channels: int, num_classes: int,
                 width2: int = 24, width1: int = 16, image_kernel: int = 3, stem_width: int = 0) -> None:
        super().__init__()
        self.project = nn.Sequential(nn.Conv2d(fused_channels, width2, 1, bias=False), nn.BatchNorm2d(width2))
        self.lateral2 = nn.Sequential(nn.Conv2d(stride2_channels, width2, 1, bias=False), nn.BatchNorm2d(width2))
        self.mix2 = _dw_block(width2, width1)
        self.image = nn.Sequential(nn.Conv2d(3, width1, image_kernel, padding=image_kernel // 2, bias=False),
                                   nn.BatchNorm2d(width1))
        self.mix1 = _dw_block(width1, width1)
        self.out = nn.Conv2d(width1, num_classes, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.stem = self.stem_mix = None
        if stem_width:
            # No BatchNorm here: a fine-tune that freezes the loaded model's statistics
            # (schedule.freeze_bn) would freeze fresh ones at mean 0, variance 1 as well.
            self.stem = nn.Sequential(nn.Conv2d(3, stem_width, 3, stride=2, padding=1), nn.ReLU(inplace=True),
                                      nn.Conv2d(stem_width, stem_width, 3, padding=1, groups=stem_width),
                                      nn.Conv2d(stem_width, width1, 1))
            self.stem_mix = nn.Sequential(nn.Conv2d(width1, width1, 3, padding=1, groups=width1),
                                          nn.Conv2d(width1, width1, 1))
            # the path's output starts at zero, so a model given a stem starts from its predictions
            nn.init.zeros_(self.stem_mix[1].weight)
            nn.init.zeros_(self.stem_mix[1].bias)

    def forward(self, fused: torch.Tensor, stride2: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
        x = F.relu(_upsample_to(self.project(fused), stride2) + self.lateral2(stride2))
        x = self.mix2(x)
        if self.stem is not None:
            s = self.stem(rgb)
            x = _upsample_to(x, s)
            x = x + self.stem_mix(F.relu(x + s))
        x = F.relu(_upsample_to(x, rgb) + self.image(rgb))
        return self.out(self.mix1(x))


class FineLateFusion(LateFusion):
    """LateFusion + FineRefinement: the same fusion and classifier at stride 4 (so a LateFusion
    checkpoint loads into it), plus the full-resolution correction. The RGB branch must offer
    ``forward_fine`` (Lite0Features).

    ``residual`` off: the head's output is the logits, and the stride-4 classifier is kept only
    so that a residual model's checkpoint loads; its upsampling (the largest single operation of
    the network on one AVX2 core after the encoders) is gone from the graph."""

    def __init__(self, rgb_branch: nn.Module, depth_branch: nn.Module, num_classes: int,
                 fusion_channels: int = 64, stride2_channels: int = 16, fusion_kernel: int = 3,
                 rgb_scale: float = 1.0, head_widths: tuple[int, int] = (24, 16), residual: bool = True,
                 image_kernel: int = 3, stem_width: int = 0) -> None:
        super().__init__(rgb_branch, depth_branch, num_classes, fusion_channels, fusion_kernel, rgb_scale)
        if not hasattr(rgb_branch, "forward_fine"):
            raise ValueError(f"fine head: the RGB branch ({type(rgb_branch).__name__}) has no stride-2 features")
        self.refine = FineRefinement(fusion_channels, stride2_channels, num_classes, *head_widths,
                                     image_kernel=image_kernel, stem_width=stem_width)
        self.residual = bool(residual)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor | None = None) -> torch.Tensor:
        stride2, fr = self.rgb_branch.forward_fine(self.rgb_input(rgb))
        fused = self.fused(fr, depth)
        head = self.refine(fused, stride2, rgb)
        return _upsample_to(self.classifier(fused), rgb) + head if self.residual else head


class ScaledInput(nn.Module):
    """Runs ``model`` at ``scale`` x the input size and returns logits at the input size.

    The edge model is trained at 256x212; deployed at 512x424 with scale 0.5 it sees the
    objects at the size it was trained on and costs a quarter of the full-size compute.
    """

    def __init__(self, model: nn.Module, scale: float) -> None:
        super().__init__()
        self.model = model
        self.scale = float(scale)

    def forward(self, rgb, depth=None):
        if self.scale == 1.0:
            return self.model(rgb, depth)
        size = [max(1, int(round(int(s) * self.scale))) for s in rgb.shape[-2:]]
        r = F.interpolate(rgb, size=size, mode="bilinear", align_corners=False)
        d = F.interpolate(depth, size=size, mode="nearest") if depth is not None else None
        full = [int(s) for s in rgb.shape[-2:]]
        return F.interpolate(self.model(r, d), size=full, mode="bilinear", align_corners=False)
