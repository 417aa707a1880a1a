"""Stage 'hha': writes frame.hha from frame.depth_clean (else frame.depth).

Gravity comes from the frame (IMU, simulator) when it has one; otherwise it is estimated
from the depth. When that fails (too few valid pixels, or a scene that does not determine
"up": one plane, such as the ground seen from above or a wall seen face-on, counted as
``hha_gravity_unsupported``) the stage falls back to the last gravity it used, or to the
configured one, and counts it (``hha_gravity_fallback``).
A frame without any valid depth gets an all-zero HHA and the flag ``hha_all_invalid``.

``resolution`` picks the size HHA is computed at: the frame's, the model's input size
(``model``, with ``bundle``: a quarter of the work at 512x424 -> 256x212, and what the
network was trained on), a fraction of it (``model/2``: for a network that averages its
depth input over blocks, as the shipped one does over 4x4), or ``WxH``. Depth is decimated
(nearest, with exact intrinsics, edge.depth.resample) and the HHA image is replicated back to
frame size, so frame.hha keeps the frame's shape and a nearest downsample to the working size
returns it exactly.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path

from ..depth.gravity import GravityEstimateError, GravityUnsupported
from ..depth.hha import ENCODINGS, HhaRanges, compute_hha, warm_up
from ..depth.resample import decimate, upsample_nearest
from ..depth.shared import MIN_GRAVITY_NORMALS, unit_vector3
from ..frame import Frame
from ..stage import StageContext


@dataclass
class HhaConfig:
    #: gupta (reference constants) | normalized (the paper's, ranges below) | ha (2 channels)
    encoding: str = "normalized"
    #: frame = use frame.gravity when present, else estimate; estimate = always estimate
    gravity: str = "frame"
    #: gravity (camera frame, pointing down) to fall back to before any has been seen
    fallback_gravity: list[float] = field(default_factory=lambda: [0.0, 1.0, 0.0])
    #: use frame.camera_height when present (height above ground); else the lowest-point rule
    use_camera_height: bool = True
    #: JSON file with the training ranges (HhaRanges.to_dict()); empty = the ranges below
    ranges_file: str = ""
    #: a model bundle whose depth encoding and ranges to use (then encoding/ranges here must agree or be default)
    bundle: str = ""
    #: the training ranges (defaults: HhaRanges')
    depth_min: float = HhaRanges.depth_min
    depth_max: float = HhaRanges.depth_max
    height_min: float = HhaRanges.height_min
    height_max: float = HhaRanges.height_max
    angle_min: float = HhaRanges.angle_min
    angle_max: float = HhaRanges.angle_max
    #: fewest normals for a gravity estimate
    min_gravity_normals: int = MIN_GRAVITY_NORMALS
    #: compute HHA at: frame (its size) | model (the bundle's input size, or the frame's if that is
    #: smaller; needs bundle) | model/N (1/N of the bundle's input size in each direction) | WxH
    resolution: str = "frame"

    def validate(self) -> None:
        if self.encoding not in ENCODINGS:
            raise ValueError(f"encoding: expected one of {', '.join(ENCODINGS)}, got {self.encoding!r}")
        if self.gravity not in ("frame", "estimate"):
            raise ValueError(f"gravity: expected 'frame' or 'estimate', got {self.gravity!r}")
        if unit_vector3(self.fallback_gravity) is None:
            raise ValueError(f"fallback_gravity: expected a non-zero [gx, gy, gz], got {self.fallback_gravity}")
        if not self.ranges_file:
            self.ranges()
        if self.resolution.startswith("model"):
            self.model_divisor()
            if not self.bundle:
                raise ValueError(f"resolution: {self.resolution!r} needs bundle = the model bundle whose input "
                                 "size to use")
        elif self.resolution != "frame":
            self.fixed_size()

    def model_divisor(self) -> int:
        """N of ``model/N`` (1 for ``model``)."""
        if self.resolution == "model":
            return 1
        n = self.resolution.removeprefix("model/")
        if self.resolution.startswith("model/") and n.isdigit() and 1 <= int(n) <= 16:
            return int(n)
        raise ValueError(f"resolution: expected model/N with N in 1..16, got {self.resolution!r}")

    def fixed_size(self) -> tuple[int, int]:
        from ..sizes import parse_size

        try:
            return parse_size(self.resolution, "resolution")
        except ValueError as exc:
            if "expected WxH" in str(exc):
                raise ValueError(f"resolution: expected frame, model, model/N or WxH (e.g. 256x212), "
                                 f"got {self.resolution!r}") from None
            raise

    def ranges(self) -> HhaRanges:
        if self.ranges_file:
            p = Path(self.ranges_file)
            try:
                return HhaRanges.from_dict(json.loads(p.read_text()))
            except FileNotFoundError:
                raise ValueError(f"ranges_file: {p}: file not found") from None
            except (json.JSONDecodeError, ValueError, TypeError) as exc:
                raise ValueError(f"ranges_file: {p}: {exc}") from None
        try:
            return HhaRanges(**{f.name: getattr(self, f.name) for f in fields(HhaRanges)})
        except ValueError as exc:
            raise ValueError(str(exc)) from None


class HhaStage:
    ROLE = "stage"
    Config = HhaConfig
    READS = ("depth",)  # depth_clean when an earlier cleanup stage made it
    WRITES = ("hha",)

    @staticmethod
    def facts(config: HhaConfig) -> dict[str, dict]:
        """frame.hha holds the bundle's encoding and ranges, or the ones configured here."""
        if config.bundle:
            return {"hha": {"bundle": config.bundle}}
        return {"hha": {"encoding": config.encoding, "ranges": config.ranges().to_dict()}}

    def __init__(self, config: HhaConfig) -> None:
        self.cfg = config

    def open(self, ctx: StageContext) -> None:
        self.ctx = ctx
        self.rng = self.cfg.ranges()
        self.encoding = self.cfg.encoding
        if self.cfg.bundle:
            # What the model was trained on, by construction: no second copy of the ranges to drift.
            from ..infer.bundle import load_bundle

            b = load_bundle(self.cfg.bundle)
            if b.depth_encoding is None:
                raise ValueError(f"bundle: {b.path} is an RGB-only model; it needs no hha stage")
            self.encoding = b.depth_encoding
            if b.depth_ranges is not None:
                self.rng = HhaRanges.from_dict(b.depth_ranges)
        self.work_size = None  # (width, height) or None = the frame's
        if self.cfg.resolution.startswith("model"):
            if not self.cfg.bundle:
                raise ValueError(f"resolution: {self.cfg.resolution!r} needs bundle = the model bundle whose input "
                                 "size to use")
            n = self.cfg.model_divisor()
            self.work_size = (max(1, b.width // n), max(1, b.height // n))
        elif self.cfg.resolution != "frame":
            self.work_size = self.cfg.fixed_size()
        self.last_gravity = unit_vector3(self.cfg.fallback_gravity)
        self.workspace = None
        if self.encoding == "gupta":
            from ..depth import hha_numba

            self.workspace = hha_numba.Workspace()  # scratch buffers reused frame to frame
        # imports, first calls and compiled kernels now, not on a live stream's first frame
        ctx.log.debug("hha: %s ready in %.2f s", self.encoding, warm_up(self.encoding, self.rng))

    def process(self, frame: Frame) -> Frame:
        depth = frame.best_depth
        gravity = frame.gravity if self.cfg.gravity == "frame" else None
        height = frame.camera_height if self.cfg.use_camera_height else None
        flags = set()
        kw = dict(encoding=self.encoding, camera_height=height, ranges=self.rng,
                  min_gravity_normals=self.cfg.min_gravity_normals, workspace=self.workspace)
        intr = frame.intrinsics
        h, w = frame.shape
        ws = self.work_size
        if ws is not None and (ws[0] > w or ws[1] > h):
            if self.cfg.resolution.startswith("model"):
                ws = None  # a frame smaller than the working size: depth is never upsampled
            else:
                raise ValueError(f"hha.resolution: {ws[0]}x{ws[1]} is larger than the {w}x{h} frame")
        if ws is not None and ws != (w, h):
            depth, intr = decimate(depth, intr, *ws)
        try:
            res = compute_hha(depth, intr, gravity=gravity, **kw)
        except GravityEstimateError as exc:
            if isinstance(exc, GravityUnsupported):
                # a wrong "up" corrupts every height and angle: flagged, and the last good one used
                self.ctx.count("hha_gravity_unsupported", 1)
                flags.add("hha_gravity_unsupported")
            self.ctx.count("hha_gravity_fallback", 1)
            self.ctx.log.debug("hha: %s; using the last gravity", exc)
            flags.add("hha_gravity_fallback")
            res = compute_hha(depth, intr, gravity=self.last_gravity, **kw)
        if res.all_invalid:
            self.ctx.count("hha_all_invalid", 1)
            flags.add("hha_all_invalid")
        else:
            if res.gravity_estimated:
                self.ctx.count("hha_gravity_estimated", 1)
            self.last_gravity = res.gravity
        return frame.derive(hha=upsample_nearest(res.image, w, h), flags=flags)

    def close(self) -> None:
        pass
