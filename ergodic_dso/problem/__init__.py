"""The coupled problem: its definition, its motion constraints and its evaluators."""

from ergodic_dso.problem.coupling import CouplingProblem, ProblemState
from ergodic_dso.problem.motion import Motion, interpolate, max_planned_speed, project_trajectories

__all__ = [
    "CouplingProblem",
    "Motion",
    "ProblemState",
    "interpolate",
    "max_planned_speed",
    "project_trajectories",
]
