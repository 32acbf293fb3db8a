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
from collections.abc import Callable
from types import ModuleType


@functools.cache
def optional_module(name: str) -> ModuleType | None:
    """The module ``name``, imported (once), or ``None`` where it cannot be imported for a
    missing optional dependency."""
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


#: the backends of the solvers with compiled CPU kernels
KERNEL_BACKENDS = ("auto", "numba", "torch")


def kernel_module(backend: str, device, load: Callable[[], ModuleType | None]
                  ) -> ModuleType | None:
    """The compiled kernels that ``load()`` imports (``None`` where numba is missing) for a
    solve on ``device`` (a ``torch.device``) with ``backend``: ``"auto"``, the module where
    numba is installed and the device is the CPU (else ``None``); ``"numba"``, the module
    (a ``ValueError`` without numba or off the CPU); ``"torch"``, ``None`` (the tensor
    operations)."""
    if backend not in KERNEL_BACKENDS:
        raise ValueError(f"backend must be one of {KERNEL_BACKENDS}, got {backend!r}")
    if backend == "torch":
        return None
    cpu = device.type == "cpu"
    module = load() if cpu else None
    if backend == "auto" or module is not None:
        return module
    if not cpu:
        raise ValueError(f"backend='numba' runs on the CPU only, got device {device}")
    raise ValueError("backend='numba' needs numba (pip install numba), which is not installed")


def moved(old: str, new: str) -> None:
    """Make the module ``old`` an alias of ``new``, with a deprecation warning."""
    warnings.warn(
        f"{old} has moved to {new}; the old path works for one release",
        DeprecationWarning,
        stacklevel=3,
    )
    sys.modules[old] = importlib.import_module(new)
