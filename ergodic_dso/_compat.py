"""Old module paths of the flat layout, kept for one release.

Each old module (``ergodic_dso.solver``, ``ergodic_dso.strategies``, ...) is a two-line file
that calls :func:`moved`: importing it warns once with a :class:`DeprecationWarning` that
names the new path, and the name then refers to the new module itself, so that every
attribute (and ``monkeypatch.setattr`` on it) reaches the code that runs.
"""

from __future__ import annotations

import importlib
import sys
import warnings


def moved(old: str, new: str) -> None:
    """Make the module ``old`` an alias of ``new``, with a deprecation warning."""
    warnings.warn(
        f"{old} has moved to {new}; the old path works for one release",
        DeprecationWarning,
        stacklevel=3,
    )
    sys.modules[old] = importlib.import_module(new)
