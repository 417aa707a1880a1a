"""Training: the paper's networks, training schedules, experiments and ONNX export (needs torch)."""
