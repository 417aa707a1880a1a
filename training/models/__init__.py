"""Model registry: architecture name -> constructor.

=============  ==========================================================  =============
name           network                                                     inputs
=============  ==========================================================  =============
rgb            SegNet (VGG16-BN encoder), mask unpooling                   rgb
rgbd_early     the same SegNet on 3+C channels (early fusion, scratch)      rgb, depth
rgb_hha        SegNet RGB branch + HHA-net (3-ch HHA), late fusion          rgb, depth
rgb_ha         SegNet RGB branch + HA-net (2-ch HA), late fusion            rgb, depth
edge_lite      2 x EfficientNet-Lite0 + light decoder, late fusion          rgb, depth
=============  ==========================================================  =============

The "-a" rows of the paper's Table II are the asynchronous *schedule* on rgb_hha/rgb_ha,
not separate architectures (see training.train).
"""
from __future__ import annotations

from dataclasses import dataclass

from torch import nn

from .efficientnet_lite import Lite0Encoder, Lite0Features, lite0_weights_available
from .hhanet import HHANet
from .nets import BranchNet, FineLateFusion, LateFusion, ScaledInput
from .segnet import SegNetFeatures

ARCHS = ("rgb", "rgbd_early", "rgb_hha", "rgb_ha", "edge_lite")
LATE_FUSION = ("rgb_hha", "rgb_ha", "edge_lite")
# depth channels each architecture expects when the config does not say (HHA 3, HA 2)
DEFAULT_DEPTH_CHANNELS = {"rgb": 0, "rgbd_early": 1, "rgb_hha": 3, "rgb_ha": 2, "edge_lite": 3}


@dataclass
class ModelSpec:
    arch: str
    num_classes: int
    depth_channels: int
    #: SegNet width multiplier (1.0 = VGG16 widths; smaller for CPU-scale experiments)
    width_mult: float = 1.0
    #: load ImageNet weights into the RGB encoder where offline weights exist (edge_lite only;
    #: no VGG weights are available offline, so SegNet starts from scratch)
    pretrained: bool = True
    #: edge_lite: average-pool the depth branch's input by this factor (1 = off)
    depth_pool: int = 1
    #: edge_lite: refine the fused stride-4 output to the input's resolution (FineLateFusion)
    fine_head: bool = False
    #: late fusion: the fusion conv's kernel, 3 (the paper) or 1
    fusion_kernel: int = 3
    #: edge_lite: the RGB branch reads the image at this scale (1.0 or 0.5; 0.5 with fine_head)
    rgb_scale: float = 1.0

    def validate(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"arch: unknown architecture {self.arch!r}; choose one of {', '.join(ARCHS)}")
        if self.num_classes < 2:
            raise ValueError(f"num_classes: expected >= 2, got {self.num_classes}")
        if self.arch != "rgb" and self.depth_channels < 1:
            raise ValueError(f"depth_channels: {self.arch} needs a depth input (>= 1 channel)")
        if self.depth_pool != 1 and self.arch != "edge_lite":
            raise ValueError(f"depth_pool: only edge_lite's depth branch can be pooled, not {self.arch}'s")
        if self.fine_head and self.arch != "edge_lite":
            raise ValueError(f"fine_head: only edge_lite has a stride-4 output to refine, not {self.arch}")
        if self.fusion_kernel not in (1, 3):
            raise ValueError(f"fusion_kernel: expected 1 or 3, got {self.fusion_kernel}")
        if self.fusion_kernel != 3 and self.arch not in LATE_FUSION:
            raise ValueError(f"fusion_kernel: {self.arch} has no fusion conv")
        if self.rgb_scale != 1.0 and not (self.arch == "edge_lite" and self.fine_head and self.rgb_scale == 0.5):
            raise ValueError(f"rgb_scale: only 0.5, and only for edge_lite with fine_head (its full-resolution "
                             f"head restores the detail), got {self.rgb_scale} for {self.arch}"
                             f"{'' if self.fine_head else ' without fine_head'}")
        if self.arch == "rgb_ha" and self.depth_channels != 2:
            raise ValueError(f"depth_channels: rgb_ha reads the 2-channel HA encoding, got {self.depth_channels}")
        if self.arch == "rgb_hha" and self.depth_channels != 3:
            raise ValueError(f"depth_channels: rgb_hha reads the 3-channel HHA encoding, got {self.depth_channels}")

    @property
    def inputs(self) -> tuple[str, ...]:
        return ("rgb",) if self.arch == "rgb" else ("rgb", "depth")


def rgb_branch(spec: ModelSpec) -> nn.Module:
    if spec.arch == "edge_lite":
        b = Lite0Features(3)
        if spec.pretrained and lite0_weights_available():
            b.encoder.load_imagenet()
        return b
    return SegNetFeatures(3, spec.width_mult)


def depth_branch(spec: ModelSpec) -> nn.Module:
    if spec.arch == "edge_lite":
        b = Lite0Features(spec.depth_channels, pool=spec.depth_pool)
        if spec.pretrained and lite0_weights_available():
            b.encoder.load_imagenet()  # stem from the mean RGB filter: a better start than random
        return b
    return HHANet(spec.depth_channels)


def build(spec: ModelSpec) -> nn.Module:
    """The full model of an architecture (what synchronous training trains and export exports)."""
    spec.validate()
    if spec.arch == "rgb":
        return BranchNet(rgb_branch(spec), spec.num_classes, "rgb")
    if spec.arch == "rgbd_early":
        return BranchNet(SegNetFeatures(3 + spec.depth_channels, spec.width_mult), spec.num_classes, "rgbd")
    if spec.fine_head:
        return FineLateFusion(rgb_branch(spec), depth_branch(spec), spec.num_classes,
                              stride2_channels=Lite0Encoder.STRIDE2_CHANNELS, fusion_kernel=spec.fusion_kernel,
                              rgb_scale=spec.rgb_scale)
    return LateFusion(rgb_branch(spec), depth_branch(spec), spec.num_classes, fusion_kernel=spec.fusion_kernel)


def build_single(spec: ModelSpec, which: str) -> BranchNet:
    """The stand-alone RGB or depth net of the asynchronous schedule's first phases."""
    spec.validate()
    if spec.arch not in LATE_FUSION:
        raise ValueError(f"schedule: asynchronous training needs a late-fusion architecture "
                         f"({', '.join(LATE_FUSION)}), got {spec.arch!r}")
    if which == "rgb":
        return BranchNet(rgb_branch(spec), spec.num_classes, "rgb")
    if which == "depth":
        return BranchNet(depth_branch(spec), spec.num_classes, "depth")
    raise ValueError(f"which: expected rgb or depth, got {which!r}")


def fuse(spec: ModelSpec, rgb_net: BranchNet, depth_net: BranchNet) -> LateFusion:
    """A LateFusion whose branches start from the two trained stand-alone nets."""
    model = build(spec)
    model.rgb_branch.load_state_dict(rgb_net.branch.state_dict())
    model.depth_branch.load_state_dict(depth_net.branch.state_dict())
    return model


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


__all__ = ["ARCHS", "LATE_FUSION", "DEFAULT_DEPTH_CHANNELS", "ModelSpec", "BranchNet", "LateFusion",
           "FineLateFusion", "ScaledInput", "build", "build_single", "fuse", "count_parameters"]


def input_normalisation(arch: str) -> dict:
    """Per-channel (x / 255 - mean) / std for each input. Lite0's ImageNet weights expect
    [-1, 1]; SegNet starts from scratch and uses the usual ImageNet statistics."""
    rgb = ([0.5] * 3, [0.5] * 3) if arch == "edge_lite" else ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225])
    return {"rgb_mean": rgb[0], "rgb_std": rgb[1], "depth_mean": 0.5, "depth_std": 0.5, "scale": 1 / 255}
