"""Model bundles: model.onnx + model.json (docs/model-bundle.md), loaded and checked up front, and
model.json written (the export and the tools that amend a bundle write it through write_model_json).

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
from ..readfile import read_bytes

BUNDLE_FORMAT = "arborseg-model-bundle"
BUNDLE_VERSION = 1
# depth_encoding.name in model.json (the training side's names) -> encoding of edge.depth.hha
DEPTH_ENCODINGS = {"hha": "normalized", "normalized": "normalized", "ha": "ha", "gupta": "gupta"}


class BundleError(ValueError):
    """A model bundle is missing, corrupt or does not fit the pipeline; the message says which side is which."""


@dataclass(frozen=True)
class InputSpec:
    name: str
    channels: int
    mean: tuple[float, ...]
    std: tuple[float, ...]
    scale: float = 1 / 255  # x * scale - mean, then / std; x is the uint8 image or encoding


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


def _req(d, key: str, where: str):
    if not isinstance(d, dict):
        raise BundleError(f"{where}: expected an object with '{key}', got {type(d).__name__}")
    if key not in d:
        raise BundleError(f"{where}: missing key '{key}'")
    return d[key]


def _input_spec(d: dict, where: str) -> InputSpec:
    if not isinstance(d, dict):
        raise BundleError(f"{where}: expected an object")
    name = str(_req(d, "name", where))
    shape = _req(d, "shape", where)
    if not (isinstance(shape, list) and len(shape) == 4 and all(isinstance(x, int) for x in shape)):
        raise BundleError(f"{where}: shape: expected [1, C, H, W], got {shape!r}")
    ch = shape[1]
    if "normalisation" not in d:
        # a silent mean 0 / std 1 would feed the network inputs it never saw (accuracy 0.77 -> 0.56)
        raise BundleError(f"{where}: missing key 'normalisation' (scale, mean and std of the input)")
    norm = d["normalisation"]
    if not isinstance(norm, dict):
        raise BundleError(f"{where}: normalisation: expected an object")
    try:
        mean = tuple(float(x) for x in norm.get("mean", [0.0] * ch))
        std = tuple(float(x) for x in norm.get("std", [1.0] * ch))
        scale = float(norm.get("scale", 1 / 255))
    except (TypeError, ValueError):
        raise BundleError(f"{where}: normalisation: mean, std and scale must be numbers") from None
    if len(mean) != ch or len(std) != ch or any(x == 0 for x in std):
        raise BundleError(f"{where}: normalisation needs {ch} mean and std values (std non-zero), "
                          f"got mean {list(mean)} std {list(std)}")
    return InputSpec(name=name, channels=ch, mean=mean, std=std, scale=scale)


def bundle_folder(path: str | Path) -> Path:
    """The bundle folder ``path`` names (the folder itself, or its model.json); it must exist."""
    p = Path(path)
    if p.is_file() and p.name == "model.json":
        p = p.parent
    if not p.exists():
        raise BundleError(f"{p}: model bundle not found")
    if not p.is_dir():
        raise BundleError(f"{p}: not a model bundle (a bundle is a folder holding model.onnx and model.json)")
    return p


def read_model_json(folder: str | Path) -> dict[str, Any]:
    """The parsed model.json of a bundle folder, as it stands (not yet validated)."""
    mj = Path(folder) / "model.json"
    data = read_bytes(mj, BundleError, missing="missing file (a bundle holds model.onnx and model.json)",
                      directory="is a directory; model.json must be a file")
    try:
        meta = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{mj}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise BundleError(f"{mj}: expected a JSON object")
    return meta


def write_model_json(folder: str | Path, meta: dict[str, Any]) -> Path:
    """Write ``meta`` as the bundle's model.json, stamped with this format and version (the first keys),
    atomically: a graph starting meanwhile reads the old file or the new one, never half of it."""
    from ..atomic import atomic_write

    doc: dict[str, Any] = {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION}
    doc.update((k, v) for k, v in meta.items() if k not in doc)
    mj = Path(folder) / "model.json"
    atomic_write(mj, json.dumps(doc, indent=1))
    return mj


def _check_format(meta: dict, where: str) -> None:
    if meta.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{where}: format is {meta.get('format')!r}, expected {BUNDLE_FORMAT!r}")
    try:
        version = int(meta.get("version", 0))
    except (TypeError, ValueError):
        raise BundleError(f"{where}: version: expected an integer, got {meta.get('version')!r}") from None
    if version > BUNDLE_VERSION:
        raise BundleError(f"{where}: bundle version {version} is newer than this runtime reads ({BUNDLE_VERSION})")


def _classes(meta: dict, where: str) -> ClassTable:
    try:
        return table_from_dict(_req(meta, "classes", where))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise BundleError(f"{where}: classes: malformed class table ({exc})") from None


def _input_size(meta: dict, where: str) -> tuple[int, int]:
    size = _req(meta, "input_size", where)
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(x, int) for x in size)):
        raise BundleError(f"{where}: input_size: expected [W, H], got {size!r}")
    width, height = size
    if width < 8 or height < 8:
        raise BundleError(f"{where}: input_size: {width}x{height} is too small")
    return width, height


def _inputs(meta: dict, where: str, width: int, height: int) -> tuple[InputSpec, InputSpec | None]:
    """The rgb input and the depth input (None for an RGB-only model), each at input_size."""
    inputs = _req(meta, "inputs", where)
    if not isinstance(inputs, list) or not inputs:
        raise BundleError(f"{where}: inputs: expected a list of input tensors")
    specs = {}
    for k, d in enumerate(inputs):
        spec = _input_spec(d, f"{where}: inputs[{k}]")
        specs[spec.name] = spec
    if "rgb" not in specs:
        raise BundleError(f"{where}: inputs: no input named 'rgb' (got {sorted(specs)})")
    for name in specs:
        shape = next(d["shape"] for d in inputs if d.get("name") == name)
        if shape[2:] != [height, width]:
            raise BundleError(f"{where}: inputs '{name}' has shape {shape}, input_size says {width}x{height}")
    return specs["rgb"], next((s for n, s in specs.items() if n != "rgb"), None)


def _depth_encoding(meta: dict, where: str, depth: InputSpec) -> tuple[str, dict[str, float] | None]:
    """The edge.depth.hha encoding that feeds ``depth`` and its training ranges."""
    de = _req(meta, "depth_encoding", where)
    if not isinstance(de, dict):
        raise BundleError(f"{where}: depth_encoding: expected an object")
    name = de.get("name")
    if not isinstance(name, str) or name not in DEPTH_ENCODINGS:
        raise BundleError(f"{where}: depth_encoding.name: {name!r} is not an encoding this runtime computes "
                          f"(expected one of {', '.join(DEPTH_ENCODINGS)})")
    enc = DEPTH_ENCODINGS[name]
    ranges = de.get("ranges")
    if enc != "gupta" and not isinstance(ranges, dict):
        raise BundleError(f"{where}: depth_encoding.ranges: the '{name}' encoding needs its training ranges")
    if isinstance(ranges, dict):
        from ..depth.hha import HhaRanges

        try:
            HhaRanges.from_dict(ranges)
        except (ValueError, TypeError) as exc:
            raise BundleError(f"{where}: depth_encoding.ranges: {exc}") from None
    want_ch = 2 if enc == "ha" else 3
    if depth.channels != want_ch:
        raise BundleError(f"{where}: input '{depth.name}' has {depth.channels} channels, encoding '{name}' has {want_ch}")
    return enc, ranges


def _output(meta: dict, where: str) -> tuple[str, str]:
    """The output tensor's name and kind (logits or labels)."""
    outputs = _req(meta, "outputs", where)
    if not isinstance(outputs, list) or not outputs or not isinstance(outputs[0], dict) or "name" not in outputs[0]:
        raise BundleError(f"{where}: outputs: expected a list with the logits tensor")
    if not isinstance(meta.get("onnx", "model.onnx"), str):
        raise BundleError(f"{where}: onnx: expected a file name, got {meta.get('onnx')!r}")
    out = outputs[0]
    return str(out["name"]), str(out.get("kind", "labels" if out["name"] == "labels" else "logits"))


def load_bundle(path: str | Path) -> ModelBundle:
    """Read and validate model.json (docs/model-bundle.md); the ONNX graph is checked by check_onnx_io."""
    p = bundle_folder(path)
    meta = read_model_json(p)
    where = str(p / "model.json")
    _check_format(meta, where)
    classes = _classes(meta, where)
    width, height = _input_size(meta, where)
    rgb, depth = _inputs(meta, where, width, height)
    enc, ranges = _depth_encoding(meta, where, depth) if depth is not None else (None, None)
    output_name, output_kind = _output(meta, where)
    arch = meta.get("architecture", {})
    arch_name = str(arch.get("arch", "?")) if isinstance(arch, dict) else str(arch)
    model_id = str(meta.get("model_id") or meta.get("run") or p.name)
    bundle = ModelBundle(
        path=p, meta=meta, model_id=model_id, architecture=arch_name, classes=classes, width=width, height=height,
        rgb=rgb, depth=depth, depth_encoding=enc, depth_ranges=ranges, output_name=output_name,
        output_kind=output_kind,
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
