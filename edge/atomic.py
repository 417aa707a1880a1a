"""Write-then-rename: a reader sees the old file or the whole new one, never half of it."""
from __future__ import annotations

import os
from pathlib import Path


def atomic_write(path: str | Path, data: bytes | str, fsync: bool = False) -> None:
    """Write ``data`` (text as UTF-8) to a hidden temporary file beside ``path``, then rename it over ``path``.

    ``fsync`` also makes the bytes durable before the rename (survives power loss, not only a crash).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)
