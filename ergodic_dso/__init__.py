"""ergodic_dso: coupled prediction and planning in the space of preference distributions.

The whole public API, re-exported on purpose.
"""

import pkgutil as _pkgutil

from ergodic_dso.distributions.base import Preference, flexibility
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.mixture import GaussianMixturePreference
from ergodic_dso.distributions.particles import ParticlePreference, TrajectorySampler
from ergodic_dso.distributions.priors import gaussian_process_noise, straight_line_intent
from ergodic_dso.measures.divergences import DIVERGENCES, ergodic_metric, kl, wasserstein2
from ergodic_dso.measures.overlaps import (
    ball_volume,
    log_overlap,
    overlap,
    overlap_to_probability,
    probability_to_overlap,
)
from ergodic_dso.measures.walls import Walls, wall_mass
from ergodic_dso.navigation.passing import passing_starts
from ergodic_dso.problem.coupling import CouplingProblem, ProblemState
from ergodic_dso.problem.motion import Motion, project_trajectories
from ergodic_dso.solvers import SOLVERS, SolveResult, shift_multipliers, shift_preference, solve
from ergodic_dso.solvers.result import Status

__version__ = "0.1.0"

# The modules of the flat layout, reachable as attributes for one release (with a warning):
# the package's top-level modules that are not private, each a shim of ergodic_dso._compat.
_MOVED = frozenset(
    m.name for m in _pkgutil.iter_modules(__path__) if not m.ispkg and not m.name.startswith("_")
)


def __getattr__(name: str):
    if name in _MOVED:
        import importlib

        return importlib.import_module(f"ergodic_dso.{name}")
    raise AttributeError(f"module 'ergodic_dso' has no attribute {name!r}")


__all__ = [
    "CouplingProblem",
    "Motion",
    "passing_starts",
    "project_trajectories",
    "ProblemState",
    "SOLVERS",
    "SolveResult",
    "Status",
    "shift_multipliers",
    "shift_preference",
    "solve",
    "DIVERGENCES",
    "GaussianMixturePreference",
    "GaussianPreference",
    "ParticlePreference",
    "Preference",
    "TrajectorySampler",
    "Walls",
    "ball_volume",
    "ergodic_metric",
    "flexibility",
    "gaussian_process_noise",
    "kl",
    "log_overlap",
    "overlap",
    "overlap_to_probability",
    "probability_to_overlap",
    "straight_line_intent",
    "wall_mass",
    "wasserstein2",
]
