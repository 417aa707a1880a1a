"""Synthetic training data: procedural broadleaf trees rendered as RGB-D with labels (docs/sim.md)."""
