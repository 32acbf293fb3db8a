"""Compatibility helpers: optional modules, and the old module paths of the flat layout.

:func:`optional_module` imports a module of the package that needs an optional dependency
(numba for the compiled kernels), or returns ``None`` where it is missing.

Each old module (``ergodic_dso.solver``, ``ergodic_dso.strategies``, ...) is a two-line file
that calls :func:`moved`: importing it warns once with a :class:`DeprecationWarning` that
names the new path, and the name then refers to the new module itself, so that every
attribute (and ``monkeypatch.setattr`` on it) reaches the code that runs.
"""

from __future__ import annotations

import functools
import importlib
import sys
import warnings
from types import ModuleType


@functools.cache
def optional_module(name: str) -> ModuleType | None:
    """The module ``name``, imported (once), or ``None`` where it cannot be imported for a
    missing optional dependency."""
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def moved(old: str, new: str) -> None:
    """Make the module ``old`` an alias of ``new``, with a deprecation warning."""
    warnings.warn(
        f"{old} has moved to {new}; the old path works for one release",
        DeprecationWarning,
        stacklevel=3,
    )
    sys.modules[old] = importlib.import_module(new)
