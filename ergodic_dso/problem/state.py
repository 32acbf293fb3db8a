"""What one evaluation of a :class:`~ergodic_dso.problem.coupling.CouplingProblem` returns."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from torch import Tensor

from ergodic_dso.distributions.base import Preference

__all__ = ["LazyState", "ProblemState"]


@dataclass
class ProblemState:
    """What one evaluation of the problem returns.

    Attributes
    ----------
    objective : Tensor ()
        ``sum_i sum_t D(P_i^t || Pbar_i^t)`` (+ the smoothness term).
    constraints : Tensor (C,)
        All constraint functions ``g``; met when ``g <= 0``.
    preferences : list[Preference]
    """

    objective: Tensor
    constraints: Tensor
    preferences: list[Preference]


class LazyState(ProblemState):
    """A :class:`ProblemState` whose preferences are built at first access (a solver reads
    them once, after its last evaluation)."""

    def __init__(self, objective: Tensor, constraints: Tensor, make: Callable[[], list]):
        self.objective = objective
        self.constraints = constraints
        self._make = make
        self._prefs: list[Preference] | None = None

    @property  # type: ignore[override]
    def preferences(self) -> list[Preference]:
        if self._prefs is None:
            self._prefs = self._make()
        return self._prefs

    @preferences.setter
    def preferences(self, value: list[Preference]) -> None:
        self._prefs = value
