"""Write-then-rename: a reader sees the old file or the whole new one, never half of it."""
from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO


@contextmanager
def atomic_open(path: str | Path, fsync: bool = False, unique: bool = False) -> Iterator[BinaryIO]:
    """A binary file to write ``path``'s new content into: a hidden temporary file beside it, renamed
    over ``path`` when the block ends, removed instead if the block raises.

    ``fsync`` also makes the bytes durable before the rename (survives power loss, not only a crash).
    ``unique`` names the temporary file after this process too, for writers in several processes that
    may write the same path at once (each renames a whole file of its own).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp" if unique else f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            yield f
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(path: str | Path, data: bytes | str, fsync: bool = False, unique: bool = False) -> None:
    """Write ``data`` (text as UTF-8) to ``path`` so that a reader sees the old file or the whole new one
    (`atomic_open`'s ``fsync`` and ``unique``)."""
    with atomic_open(path, fsync, unique) as f:
        f.write(data.encode() if isinstance(data, str) else data)
