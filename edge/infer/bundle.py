"""Model bundles: model.onnx + model.json (docs/model-bundle.md), loaded and checked up front.

Everything that can be wrong with a bundle is found when the graph starts, never mid-flight:
a missing or corrupt file, a model.json without a key, ONNX inputs that do not match what
model.json promises, or a depth encoding that differs from the pipeline's.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..classes import ClassTable, table_from_dict

BUNDLE_FORMAT = "arborseg-model"
BUNDLE_VERSION = 1
DEPTH_ENCODINGS = ("normalized", "ha", "gupta")


class BundleError(ValueError):
    """A model bundle is missing, corrupt or does not fit the pipeline; the message says which side is which."""


@dataclass(frozen=True)
class InputSpec:
    name: str
    channels: int
    mean: tuple[float, ...]
    std: tuple[float, ...]


@dataclass
class ModelBundle:
    path: Path
    meta: dict[str, Any]
    model_id: str
    architecture: str
    classes: ClassTable
    width: int
    height: int
    rgb: InputSpec
    depth: InputSpec | None
    depth_encoding: str | None
    depth_ranges: dict[str, float] | None
    output_name: str
    output_kind: str  # logits | labels
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def onnx_path(self) -> Path:
        return self.path / self.meta.get("onnx", "model.onnx")


def _req(d: dict, key: str, where: str):
    if key not in d:
        raise BundleError(f"{where}: missing key '{key}'")
    return d[key]


def _input_spec(d: dict, where: str, channels_default: int) -> InputSpec:
    ch = int(d.get("channels", channels_default))
    mean = tuple(float(x) for x in d.get("mean", [0.0] * ch))
    std = tuple(float(x) for x in d.get("std", [1.0] * ch))
    if len(mean) != ch or len(std) != ch or any(s == 0 for s in std):
        raise BundleError(f"{where}: mean and std need {ch} values each (std non-zero), got mean {list(mean)} std {list(std)}")
    return InputSpec(name=str(_req(d, "name", where)), channels=ch, mean=mean, std=std)


def load_bundle(path: str | Path) -> ModelBundle:
    """Read and validate model.json (not the ONNX graph; see check_onnx_io)."""
    p = Path(path)
    if p.is_file() and p.name == "model.json":
        p = p.parent
    mj = p / "model.json"
    if not p.exists():
        raise BundleError(f"{p}: model bundle not found")
    try:
        meta = json.loads(mj.read_text())
    except FileNotFoundError:
        raise BundleError(f"{mj}: missing file (a bundle holds model.onnx and model.json)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{mj}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise BundleError(f"{mj}: expected a JSON object")
    try:
        return _parse_meta(p, meta, str(mj))
    except BundleError:
        raise
    except (TypeError, ValueError, AttributeError, KeyError, OverflowError) as exc:
        # a value of the wrong JSON type somewhere (a string for a number, a list for an object)
        raise BundleError(f"{mj}: malformed model.json ({type(exc).__name__}: {exc})") from None


def _parse_meta(p: Path, meta: dict, where: str) -> ModelBundle:
    if meta.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{where}: format is {meta.get('format')!r}, expected {BUNDLE_FORMAT!r}")
    if int(meta.get("version", 0)) > BUNDLE_VERSION:
        raise BundleError(f"{where}: bundle version {meta.get('version')} is newer than this runtime reads ({BUNDLE_VERSION})")
    try:
        classes = table_from_dict(_req(meta, "classes", where))
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"{where}: classes: malformed class table ({exc})") from None
    inp = _req(meta, "input", where)
    if not isinstance(inp, dict):
        raise BundleError(f"{where}: input: expected an object")
    width, height = int(_req(inp, "width", f"{where}: input")), int(_req(inp, "height", f"{where}: input"))
    if width < 8 or height < 8:
        raise BundleError(f"{where}: input: size {width}x{height} is too small")
    rgb = _input_spec(_req(inp, "rgb", f"{where}: input"), f"{where}: input.rgb", 3)
    depth = enc = ranges = None
    if inp.get("depth") is not None:
        d = inp["depth"]
        enc = str(_req(d, "encoding", f"{where}: input.depth"))
        if enc not in DEPTH_ENCODINGS:
            raise BundleError(f"{where}: input.depth.encoding: {enc!r} unknown (expected one of {', '.join(DEPTH_ENCODINGS)})")
        depth = _input_spec(d, f"{where}: input.depth", 2 if enc == "ha" else 3)
        ranges = d.get("ranges")
        if enc != "gupta" and not isinstance(ranges, dict):
            raise BundleError(f"{where}: input.depth.ranges: the '{enc}' encoding needs its training ranges")
    out = _req(meta, "output", where)
    kind = str(out.get("kind", "logits"))
    if kind not in ("logits", "labels"):
        raise BundleError(f"{where}: output.kind: expected 'logits' or 'labels', got {kind!r}")
    bundle = ModelBundle(
        path=p, meta=meta, model_id=str(meta.get("model_id", p.name)), architecture=str(meta.get("architecture", "?")),
        classes=classes, width=width, height=height, rgb=rgb, depth=depth, depth_encoding=enc, depth_ranges=ranges,
        output_name=str(_req(out, "name", f"{where}: output")), output_kind=kind,
    )
    if not bundle.onnx_path.exists():
        raise BundleError(f"{bundle.onnx_path}: missing file (model.json names it)")
    return bundle


def check_onnx_io(bundle: ModelBundle, session) -> None:
    """Compare the ONNX graph's inputs/outputs with model.json; a mismatch names both sides."""
    got = {i.name: i for i in session.get_inputs()}
    want = {bundle.rgb.name: bundle.rgb.channels}
    if bundle.depth is not None:
        want[bundle.depth.name] = bundle.depth.channels
    for name, ch in want.items():
        if name not in got:
            raise BundleError(f"{bundle.onnx_path}: has inputs {sorted(got)}, but model.json expects an input '{name}'")
        shape = got[name].shape
        if len(shape) != 4:
            raise BundleError(f"{bundle.onnx_path}: input '{name}' has shape {shape}, model.json expects [1, {ch}, H, W]")
        for axis, expect in ((1, ch), (2, bundle.height), (3, bundle.width)):
            if isinstance(shape[axis], int) and shape[axis] != expect:
                raise BundleError(
                    f"{bundle.onnx_path}: input '{name}' has shape {shape}, but model.json says "
                    f"[1, {ch}, {bundle.height}, {bundle.width}]"
                )
    extra = set(got) - set(want)
    if extra:
        raise BundleError(f"{bundle.onnx_path}: has inputs {sorted(extra)} that model.json does not describe")
    outs = [o.name for o in session.get_outputs()]
    if bundle.output_name not in outs:
        raise BundleError(f"{bundle.onnx_path}: outputs are {outs}, model.json expects '{bundle.output_name}'")
