"""Read a whole file, or fail with one line that names it."""
from __future__ import annotations

from pathlib import Path


def read_bytes(path: str | Path, error: type[Exception], *, missing: str = "missing file",
               directory: str = "is a directory, not a file", what: str = "it") -> bytes:
    """The bytes of ``path``. A path that does not exist, is a directory or cannot be read raises
    ``error`` (a one-line message, no traceback chained): ``"<path>: <missing>"``,
    ``"<path>: <directory>"`` or ``"<path>: cannot read <what> (<reason>)"``."""
    p = Path(path)
    try:
        return p.read_bytes()
    except FileNotFoundError:
        raise error(f"{p}: {missing}") from None
    except IsADirectoryError:
        raise error(f"{p}: {directory}") from None
    except OSError as exc:
        raise error(f"{p}: cannot read {what} ({exc.strerror or exc})") from None
