"""Depth maths: pure functions on numpy arrays (cleanup, HHA, sensor noise). No I/O, no runner."""
