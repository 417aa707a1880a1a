"""A bundle's self-test: does this CPU's onnxruntime compute what the bundle was checked to compute?

The bundle carries ``probe.npz``: one fixed input (the uint8 RGB image and depth encoding at the
network's input size), the labels the graph gives for it when onnxruntime runs it unfused
(ORT_DISABLE_ALL: every QuantizeLinear / DequantizeLinear and float op as written, the same on
every CPU) and the per-class mean of those logits as a checksum. At open() the infer stage runs
the probe through the session it will use and compares: a fused INT8 kernel that saturates on
this CPU changes the labels long before it changes anything else.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..atomic import atomic_write
from .bundle import BundleError, ModelBundle
from .tensors import argmax_channels, to_input

PROBE_FILE = "probe.npz"
#: below this share of the probe's pixels labelled as in the reference, the session is wrong here
MIN_AGREEMENT = 0.99


@dataclass(frozen=True)
class ProbeResult:
    agreement: float
    #: largest |difference| of the per-class mean logits against the reference
    checksum_delta: float

    @property
    def ok(self) -> bool:
        return self.agreement >= MIN_AGREEMENT


def feeds(bundle: ModelBundle, rgb: np.ndarray, depth: np.ndarray | None) -> dict[str, np.ndarray]:
    """The network's input tensors for uint8 images (normalised as model.json says)."""
    out = {bundle.rgb.name: to_input(rgb, bundle.width, bundle.height, bundle.rgb.mean, bundle.rgb.std,
                                     scale=bundle.rgb.scale)}
    if bundle.depth is not None:
        if depth is None:
            raise BundleError(f"{bundle.path}: model needs a depth input")
        out[bundle.depth.name] = to_input(depth, bundle.width, bundle.height, bundle.depth.mean, bundle.depth.std,
                                          nearest=True, scale=bundle.depth.scale)
    return out


def check_output(bundle: ModelBundle, out: np.ndarray) -> None:
    """The network's output has the bundle's class count, the input size and only finite values."""
    k, h, w = len(bundle.classes.names), bundle.height, bundle.width
    want = (1, h, w) if bundle.output_kind == "labels" else (1, k, h, w)
    if tuple(out.shape) != want:
        raise BundleError(f"{bundle.onnx_path}: output '{bundle.output_name}' has shape {list(out.shape)}, "
                          f"model.json promises {list(want)} ({k} classes at {w}x{h})")
    if bundle.output_kind == "labels":
        if out.size and int(out.max()) >= k:
            raise BundleError(f"{bundle.onnx_path}: labels output holds class id {int(out.max())}; "
                              f"the bundle's table has {k} classes")
    elif not np.isfinite(out).all():
        raise BundleError(f"{bundle.onnx_path}: the network's output holds NaN or infinite values")


def labels_of(bundle: ModelBundle, out: np.ndarray) -> np.ndarray:
    return out[0].astype(np.uint8) if bundle.output_kind == "labels" else argmax_channels(out[0])


def checksum(bundle: ModelBundle, out: np.ndarray) -> np.ndarray:
    if bundle.output_kind == "labels":
        return np.bincount(out.ravel().astype(np.int64), minlength=len(bundle.classes.names)).astype(np.float64)
    return out[0].reshape(out.shape[1], -1).mean(axis=1, dtype=np.float64)


def make_probe(bundle: ModelBundle, rgb: np.ndarray, depth: np.ndarray | None, session=None) -> dict:
    """Write ``probe.npz`` into the bundle from one input, with the reference taken from an unfused
    session (or ``session``); returns the ``self_test`` entry for model.json."""
    from .session import create_session

    if session is None:
        session, _ = create_session(bundle.onnx_path, ["CPUExecutionProvider"], threads=1, optimization="disabled")
    out = session.run([bundle.output_name], feeds(bundle, rgb, depth))[0]
    check_output(bundle, out)
    arrays = {"rgb": np.ascontiguousarray(rgb, np.uint8), "labels": labels_of(bundle, out),
              "checksum": checksum(bundle, out)}
    if depth is not None:
        arrays["depth"] = np.ascontiguousarray(depth, np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write(bundle.path / PROBE_FILE, buf.getvalue())
    return {"file": PROBE_FILE, "reference": "onnxruntime CPU, ORT_DISABLE_ALL (the graph as written, unfused)",
            "min_label_agreement": MIN_AGREEMENT, "pixels": int(arrays["labels"].size)}


def load_probe(bundle: ModelBundle) -> dict[str, np.ndarray] | None:
    """The probe's arrays, or None when the bundle has no probe.npz."""
    path = Path(bundle.path) / PROBE_FILE
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            probe = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise BundleError(f"{path}: unreadable self-test probe ({exc})") from None
    k = len(bundle.classes.names)
    missing = [key for key in ("rgb", "labels", "checksum") + (("depth",) if bundle.depth else ()) if key not in probe]
    if missing:
        raise BundleError(f"{path}: self-test probe lacks {', '.join(missing)}")
    if probe["labels"].shape != (bundle.height, bundle.width) or probe["checksum"].shape != (k,):
        raise BundleError(f"{path}: self-test probe has labels {list(probe['labels'].shape)} and checksum "
                          f"{list(probe['checksum'].shape)}; the bundle wants {bundle.height}x{bundle.width} and {k}")
    return probe


def run_probe(bundle: ModelBundle, session) -> ProbeResult | None:
    """Run the bundle's probe through ``session``; None when the bundle carries no probe."""
    probe = load_probe(bundle)
    if probe is None:
        return None
    out = session.run([bundle.output_name], feeds(bundle, probe["rgb"], probe.get("depth")))[0]
    check_output(bundle, out)
    agreement = float((labels_of(bundle, out) == probe["labels"]).mean())
    delta = float(np.abs(checksum(bundle, out) - probe["checksum"]).max())
    return ProbeResult(agreement=agreement, checksum_delta=delta)
