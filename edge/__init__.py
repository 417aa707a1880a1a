"""ArborSeg edge runtime: the stream graph that runs on the companion computer.

Importing edge must stay cheap and must never pull in torch, training or sim_sources.
"""
__version__ = "0.1.0"
