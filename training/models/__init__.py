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

from torch import nn

from ..model_spec import ARCHS, DEFAULT_DEPTH_CHANNELS, LATE_FUSION, ModelSpec
from .efficientnet_lite import Lite0Encoder, Lite0Features, lite0_weights_available
from .hhanet import HHANet
from .nets import BranchNet, FineLateFusion, LateFusion, ScaledInput
from .segnet import SegNetFeatures


#: model.rgb_downsample -> where the RGB encoder halves the full-size image itself ("mean": it
#: reads the image block-averaged instead, LateFusion.rgb_input)
RGB_HALVE = {"mean": "", "conv": "stem", "block0": "block0"}


def rgb_branch(spec: ModelSpec) -> nn.Module:
    if spec.arch == "edge_lite":
        b = Lite0Features(3, halve=RGB_HALVE[spec.rgb_downsample])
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
                              # an encoder that halves the image itself reads it at full size
                              rgb_scale=spec.rgb_scale if spec.rgb_downsample == "mean" else 1.0,
                              head_widths=(spec.fine_width2, spec.fine_width1),
                              residual=spec.fine_residual, image_kernel=spec.fine_image_kernel,
                              stem_width=spec.fine_stem)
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
