"""What one evaluation of a :class:`~ergodic_dso.problem.coupling.CouplingProblem` returns."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ergodic_dso.distributions.base import Preference

__all__ = ["ArrayState", "LazyState", "ProblemState"]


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


class ArrayState(LazyState):
    """A :class:`LazyState` of an evaluation in NumPy: the objective (a float) and the
    constraints ``(C,)`` become tensors of ``dtype`` at first access (the line search of an
    array-level solver reads most evaluations' values as NumPy and never their tensors)."""

    def __init__(
        self, objective: float, constraints: np.ndarray, dtype: torch.dtype,
        make: Callable[[], list],
    ):
        self._value = (objective, constraints, dtype)
        self._tensors: tuple[Tensor, Tensor] | None = None
        self._make = make
        self._prefs = None

    def _built(self) -> tuple[Tensor, Tensor]:
        if self._tensors is None:
            f, g, dtype = self._value
            self._tensors = (torch.tensor(f, dtype=dtype), torch.from_numpy(g).to(dtype))
        return self._tensors

    @property  # type: ignore[override]
    def objective(self) -> Tensor:
        return self._built()[0]

    @objective.setter
    def objective(self, value: Tensor) -> None:
        self._tensors = (value, self._built()[1])

    @property  # type: ignore[override]
    def constraints(self) -> Tensor:
        return self._built()[1]

    @constraints.setter
    def constraints(self, value: Tensor) -> None:
        self._tensors = (self._built()[0], value)
