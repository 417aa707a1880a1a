"""ONNX inference: model bundles, pre/post-processing (pure), and the onnxruntime session."""
