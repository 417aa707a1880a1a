"""The run's own output folder: ``{run}`` in an output path becomes this process's run id.

The default graph writes into ``out/runs/{run}/...``, so `arborseg run` after `arborseg demo` (or
after another run) never meets a recording it would refuse to overwrite, and the images of two
runs never mix. The id is the start time (UTC, to the millisecond), fixed once per process.
"""
from __future__ import annotations

import time

_RUN_ID: str | None = None


def run_id() -> str:
    global _RUN_ID
    if _RUN_ID is None:
        t = time.time()
        _RUN_ID = time.strftime("%Y%m%d-%H%M%S", time.gmtime(t)) + f"-{int(t * 1000) % 1000:03d}"
    return _RUN_ID


def expand(path: str) -> str:
    """``path`` with ``{run}`` replaced by the run id (other text unchanged)."""
    return path.replace("{run}", run_id())
