"""Preferences: per-step distributions over positions (Gaussian, mixture, particles)."""

from ergodic_dso.distributions.preferences import *  # noqa: F403
from ergodic_dso.distributions.preferences import __all__ as __all__
