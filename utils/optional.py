"""Packages that only some commands need: a one-line error naming the package when it is missing."""

from __future__ import annotations

import importlib
from types import ModuleType

INSTALL = "pip install -r requirements.txt -c constraints.txt"


class MissingPackageError(ImportError):
    """A package a command needs is not installed; the message says which and how to install it."""


def require(module: str, needed_for: str, package: str | None = None) -> ModuleType:
    """Import ``module``, or raise MissingPackageError saying that ``needed_for`` needs ``package``."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise MissingPackageError(f"{needed_for} needs the '{package or module}' package, which is not installed "
                                  f"({type(e).__name__}: {e}); install the requirements: {INSTALL}") from e
