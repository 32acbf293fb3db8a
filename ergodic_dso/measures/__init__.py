"""Measures between preferences: overlaps (pair safety), wall masses, divergences."""

from ergodic_dso.measures.divergences import *  # noqa: F403
from ergodic_dso.measures.divergences import __all__ as _divergences_all
from ergodic_dso.measures.safety import *  # noqa: F403
from ergodic_dso.measures.safety import __all__ as _safety_all

__all__ = [*_safety_all, *_divergences_all]
