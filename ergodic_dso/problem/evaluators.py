"""Which evaluator evaluates a :class:`~ergodic_dso.problem.coupling.CouplingProblem`.

An evaluator is built once from a problem and holds the constants of its evaluation; the
problem builds its own at first use (``CouplingProblem.evaluator``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ergodic_dso.problem.gaussian import GaussianEvaluator
from ergodic_dso.problem.reference import ReferenceEvaluator

if TYPE_CHECKING:
    from ergodic_dso.problem.coupling import CouplingProblem

__all__ = ["EVALUATORS", "evaluator_for"]

#: The evaluators, fastest first; :func:`evaluator_for` takes the first that applies.
EVALUATORS: list[type[ReferenceEvaluator]] = [GaussianEvaluator, ReferenceEvaluator]


def evaluator_for(problem: CouplingProblem) -> ReferenceEvaluator:
    """The fastest evaluator of :data:`EVALUATORS` whose ``applies(problem)`` holds."""
    for cls in EVALUATORS:
        if cls.applies(problem):
            return cls(problem)
    return ReferenceEvaluator(problem)
