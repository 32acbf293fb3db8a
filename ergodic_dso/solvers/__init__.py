"""Solvers of a coupled problem, behind one front door: :func:`solve`."""

from ergodic_dso.solvers.al import *  # noqa: F403
from ergodic_dso.solvers.al import __all__ as __all__
