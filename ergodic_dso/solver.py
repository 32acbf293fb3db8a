"""Deprecated path of :mod:`ergodic_dso.solvers` (kept for one release)."""

from ergodic_dso._compat import moved

moved(__name__, "ergodic_dso.solvers")
