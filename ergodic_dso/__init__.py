"""ergodic_dso: coupled prediction and planning in the space of preference distributions.

The whole public API, re-exported on purpose.
"""

from ergodic_dso.divergences import DIVERGENCES, ergodic_metric, kl, wasserstein2
from ergodic_dso.motion import Motion, project_trajectories
from ergodic_dso.passing import passing_starts
from ergodic_dso.preferences import (
    GaussianMixturePreference,
    GaussianPreference,
    ParticlePreference,
    Preference,
    flexibility,
    gaussian_process_noise,
    straight_line_intent,
)
from ergodic_dso.problem import CouplingProblem, ProblemState
from ergodic_dso.safety import (
    Walls,
    ball_volume,
    log_overlap,
    overlap,
    overlap_to_probability,
    probability_to_overlap,
    wall_mass,
)
from ergodic_dso.solver import SOLVERS, SolveResult, shift_multipliers, shift_preference, solve

__version__ = "0.1.0"

__all__ = [
    "CouplingProblem",
    "Motion",
    "passing_starts",
    "project_trajectories",
    "ProblemState",
    "SOLVERS",
    "SolveResult",
    "shift_multipliers",
    "shift_preference",
    "solve",
    "DIVERGENCES",
    "GaussianMixturePreference",
    "GaussianPreference",
    "ParticlePreference",
    "Preference",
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
