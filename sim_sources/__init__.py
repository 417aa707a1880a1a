"""Synthetic data: procedural broadleaf trees rendered as RGB-D with labels."""
