"""The coupled problem: its definition, its motion constraints and its evaluators."""

from ergodic_dso.problem.coupling import CouplingProblem, ProblemState
from ergodic_dso.problem.evaluators import EVALUATORS, evaluator_for
from ergodic_dso.problem.gaussian import GaussianEvaluator, compile_kernels
from ergodic_dso.problem.motion import Motion, interpolate, max_planned_speed, project_trajectories
from ergodic_dso.problem.particles import ParticleTables
from ergodic_dso.problem.reference import ReferenceEvaluator

__all__ = [
    "EVALUATORS",
    "CouplingProblem",
    "GaussianEvaluator",
    "Motion",
    "ParticleTables",
    "ProblemState",
    "ReferenceEvaluator",
    "compile_kernels",
    "evaluator_for",
    "interpolate",
    "max_planned_speed",
    "project_trajectories",
]
