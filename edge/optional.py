"""Importing the libraries of an optional extra, with the one-line install hint on failure."""
from __future__ import annotations

import importlib
from types import ModuleType


class ExtraMissing(RuntimeError):
    """A module of an optional extra is not installed; the message says how to install it."""


def require(module: str, extra: str, package: str) -> ModuleType:
    """Import ``module`` (of the PyPI ``package`` in the arborseg extra ``extra``), or raise
    ExtraMissing with the command that installs it."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name is not None and exc.name.split(".")[0] != module.split(".")[0]:
            raise  # the library is there but one of its own imports failed: a real error
        raise ExtraMissing(
            f"this needs the Python module '{module.split('.')[0]}' ({package}), which is not installed: "
            f"pip install -e '.[{extra}]' (from the repository)") from None
