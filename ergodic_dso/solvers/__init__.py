"""Solvers of a coupled problem, behind one front door: :func:`solve`.

:mod:`~ergodic_dso.solvers.result` (what every solver returns), :mod:`~.warm` (warm
starts), :mod:`~.quasi_newton`, :mod:`~.al` (the augmented Lagrangian), :mod:`~.ibr`,
:mod:`~.dual` and :mod:`~.trajectory` (the exact-dual solvers of particle problems),
:mod:`~.batched` (many scenes in one solve); the front door dispatches by name
(:data:`SOLVERS`).
"""

from ergodic_dso.solvers._compile import compile_kernels, ensure_compiled
from ergodic_dso.solvers._front import AUTO, SOLVERS, pick_method, solve
from ergodic_dso.solvers.result import SolveResult, Status
from ergodic_dso.solvers.warm import (
    WarmStart,
    receding_candidates,
    shift_curvature,
    shift_multipliers,
    shift_preference,
)

__all__ = [
    "AUTO",
    "SOLVERS",
    "SolveResult",
    "Status",
    "WarmStart",
    "compile_kernels",
    "ensure_compiled",
    "pick_method",
    "receding_candidates",
    "shift_curvature",
    "shift_multipliers",
    "shift_preference",
    "solve",
]
