"""Deprecated path of :mod:`ergodic_dso.solvers.al` (kept for one release)."""

from ergodic_dso._compat import moved

moved(__name__, "ergodic_dso.solvers.al")
