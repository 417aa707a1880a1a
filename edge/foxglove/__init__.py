"""Foxglove: the channels of a frame stream (shared), the MCAP export of recordings and the
live WebSocket sink. foxglove-sdk is imported on first use (extra ``foxglove``)."""
