"""What a network is: its architecture and the options that shape it (ModelSpec), without torch,
so that a training config can read and check its [model] section before torch is imported.
training.models builds the network of a spec; training.config derives [model] from it."""
from __future__ import annotations

from dataclasses import dataclass

ARCHS = ("rgb", "rgbd_early", "rgb_hha", "rgb_ha", "edge_lite")
LATE_FUSION = ("rgb_hha", "rgb_ha", "edge_lite")
# depth channels each architecture expects when the config does not say (HHA 3, HA 2)
DEFAULT_DEPTH_CHANNELS = {"rgb": 0, "rgbd_early": 1, "rgb_hha": 3, "rgb_ha": 2, "edge_lite": 3}


@dataclass
class ModelSpec:
    #: one of ARCHS (the table in training.models)
    arch: str
    #: 6, or 4 (the classes merged, edge.classes.six_to_four); a training run takes it from data.num_classes
    num_classes: int
    #: channels of the depth input (0 for rgb); a training run takes them from its depth encoding
    depth_channels: int
    #: SegNet width multiplier (1.0 = VGG16 widths; smaller for CPU-scale experiments)
    width_mult: float = 1.0
    #: load ImageNet weights into the RGB encoder where offline weights exist (edge_lite only;
    #: no VGG weights are available offline, so SegNet starts from scratch)
    pretrained: bool = True
    #: edge_lite only: the depth branch reads its input average-pooled by this factor (1 = off;
    #: 2 = a quarter of its compute, see training.models.efficientnet_lite.Lite0Features)
    depth_pool: int = 1
    #: edge_lite only: refine the fused stride-4 output to the input's resolution (FineLateFusion:
    #: the stride-2 encoder features and the image as skips; training.models.nets.FineRefinement)
    fine_head: bool = False
    #: late fusion: the fusion conv's kernel, 3 (the paper's) or 1 (a sixth of the edge model's compute less)
    fusion_kernel: int = 3
    #: edge_lite with fine_head: the RGB branch reads the image at this scale (1.0, or 0.5 for a
    #: quarter of its compute; the full-resolution head keeps the detail)
    rgb_scale: float = 1.0
    #: edge_lite with rgb_scale 0.5: how the RGB branch gets to half size. "mean": a 2x2 block
    #: mean of the image before the encoder; "conv": the encoder's stem reads the full-size image
    #: with a 6x6 stride-4 kernel, which a model given it starts as that mean followed by the 3x3
    #: stride-2 stem, and which can learn to keep what the mean averages away (1-2 px twigs);
    #: "block0": the stem and the first block run on the full-size image (the fine head's
    #: stride-2 skip then comes from it) and their output is block-averaged for the rest
    rgb_downsample: str = "mean"
    #: edge_lite with fine_head: the head's channels at stride 2 and at full resolution. The
    #: full-resolution convs and the upsampling into them are most of the head's cost, which
    #: grows with these widths.
    fine_width2: int = 24
    fine_width1: int = 16
    #: edge_lite with fine_head: the head's output is a correction added to the stride-4
    #: classifier's upsampled logits (true), or the logits themselves (false: no upsampling of the
    #: stride-4 logits, a sixth of the shipped network's full-resolution work less)
    fine_residual: bool = True
    #: edge_lite with fine_head: the kernel of the head's conv over the full-size image, 3 or 1
    fine_image_kernel: int = 3
    #: edge_lite with fine_head: channels of a shallow path over the full-size image at stride 2
    #: (a strided 3x3 conv and a depthwise-separable one) whose features join the head between its
    #: stride-4 and full-resolution steps; 0 = none. With rgb_scale 0.5 the encoder never sees the
    #: image at full size, and thin twigs are lost in its 2x2 average.
    fine_stem: int = 0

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
        if self.rgb_downsample not in ("mean", "conv", "block0"):
            raise ValueError(f"rgb_downsample: expected mean, conv or block0, got {self.rgb_downsample!r}")
        if self.rgb_downsample != "mean" and self.rgb_scale != 0.5:
            raise ValueError(f"rgb_downsample: {self.rgb_downsample} replaces the half-size RGB input's block "
                             f"mean; it needs rgb_scale = 0.5, got {self.rgb_scale}")
        if (self.fine_width2, self.fine_width1) != (24, 16) and not self.fine_head:
            raise ValueError("fine_width2, fine_width1: the fine head's widths need fine_head")
        if (not self.fine_residual or self.fine_image_kernel != 3) and not self.fine_head:
            raise ValueError("fine_residual, fine_image_kernel: options of the fine head; they need fine_head")
        if self.fine_stem and not self.fine_head:
            raise ValueError("fine_stem: a path into the fine head; it needs fine_head")
        if not 0 <= self.fine_stem <= 64:
            raise ValueError(f"fine_stem: expected 0 (none) to 64 channels, got {self.fine_stem}")
        if self.fine_image_kernel not in (1, 3):
            raise ValueError(f"fine_image_kernel: expected 3 or 1, got {self.fine_image_kernel}")
        if not (1 <= self.fine_width1 <= 64 and 1 <= self.fine_width2 <= 64):
            raise ValueError(f"fine_width2, fine_width1: expected 1..64 channels, got {self.fine_width2}, "
                             f"{self.fine_width1}")
        if self.arch == "rgb_ha" and self.depth_channels != 2:
            raise ValueError(f"depth_channels: rgb_ha reads the 2-channel HA encoding, got {self.depth_channels}")
        if self.arch == "rgb_hha" and self.depth_channels != 3:
            raise ValueError(f"depth_channels: rgb_hha reads the 3-channel HHA encoding, got {self.depth_channels}")

    @property
    def inputs(self) -> tuple[str, ...]:
        return ("rgb",) if self.arch == "rgb" else ("rgb", "depth")
