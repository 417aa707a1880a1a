"""A weight-free test network built with onnx.helper: per-pixel linear maps of rgb and depth -> 6 logits.

Its output can be recomputed in numpy exactly, so tests can check the stage's labels value by value.
"""
import json

import numpy as np

from edge.classes import SIX

MEAN, STD = [0.5, 0.5, 0.5], [0.25, 0.25, 0.25]


def make_bundle(path, width=32, height=24, depth_channels=3, encoding="normalized", seed=0, rgb_name="rgb",
                classes=SIX, k=6):
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    w_rgb = rng.normal(size=(k, 3, 1, 1)).astype(np.float32)
    w_d = rng.normal(size=(k, depth_channels, 1, 1)).astype(np.float32) if depth_channels else None
    inputs = [helper.make_tensor_value_info(rgb_name, TensorProto.FLOAT, [1, 3, height, width])]
    inits = [numpy_helper.from_array(w_rgb, "w_rgb")]
    nodes = [helper.make_node("Conv", [rgb_name, "w_rgb"], ["a"])]
    if depth_channels:
        inputs.append(helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, depth_channels, height, width]))
        inits.append(numpy_helper.from_array(w_d, "w_d"))
        nodes += [helper.make_node("Conv", ["depth", "w_d"], ["b"]), helper.make_node("Add", ["a", "b"], ["logits"])]
    else:
        nodes.append(helper.make_node("Identity", ["a"], ["logits"]))
    graph = helper.make_graph(nodes, "tiny", inputs, [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, k, height, width])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    path.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path / "model.onnx"))
    enc_name = {"normalized": "hha", "ha": "ha", "gupta": "gupta"}.get(encoding, encoding)
    meta = {
        "format": "arborseg-model-bundle", "version": 1, "run": f"tiny-{seed}",
        "architecture": {"arch": "tiny-linear"}, "classes": classes.to_dict(),
        "input_size": [width, height],
        "inputs": [{"name": rgb_name, "shape": [1, 3, height, width], "dtype": "float32",
                    "normalisation": {"scale": 1 / 255, "mean": MEAN, "std": STD}}],
        "outputs": [{"name": "logits", "shape": [1, k, height, width], "dtype": "float32"}],
    }
    if depth_channels:
        meta["inputs"].append({"name": "depth", "shape": [1, depth_channels, height, width], "dtype": "float32",
                               "normalisation": {"scale": 1 / 255, "mean": [0.0] * depth_channels,
                                                 "std": [1.0] * depth_channels}})
        meta["depth_encoding"] = {"name": enc_name, "channels": depth_channels,
                                  "ranges": {"depth_min": 0.5, "depth_max": 20.0, "height_min": -1.0,
                                             "height_max": 25.0, "angle_min": 0.0, "angle_max": 180.0}}
    (path / "model.json").write_text(json.dumps(meta))
    return w_rgb, w_d


def reference_labels(rgb_small, hha_small, w_rgb, w_d):
    """numpy forward pass of the tiny network on already-resized uint8 inputs."""
    x = (rgb_small.astype(np.float32) / 255 - np.float32(0.5)) / np.float32(0.25)
    z = np.einsum("hwc,kc->khw", x, w_rgb[:, :, 0, 0])
    if w_d is not None:
        d = hha_small.astype(np.float32) / 255
        z = z + np.einsum("hwc,kc->khw", d, w_d[:, :, 0, 0])
    return np.argmax(z, axis=0).astype(np.uint8), z
