"""What every solver returns: :class:`SolveResult`, its :class:`Status`, and the one
builder of results, :func:`build_result`."""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum

from torch import Tensor

from ergodic_dso.distributions.base import Preference
from ergodic_dso.problem.coupling import CouplingProblem, ProblemState

__all__ = ["SolveResult", "Status", "build_result", "max_violation", "result_from_state"]


class Status(str, Enum):
    """How a solve ended. A ``str``: it compares equal to its value (``status ==
    "converged"``), prints as it (``f"{status}"``) and is written to JSON as it."""

    CONVERGED = "converged"  # the constraints met within tol, the stopping rule satisfied
    MAX_ITERATIONS = "max_iterations"  # the iteration budget spent first
    INFEASIBLE = "infeasible"  # the bounds cannot be met (reported by the solver)
    FAILED = "failed"  # non-finite values
    UNCONSTRAINED = "unconstrained"  # a method that does not enforce the constraints (ibr)
    TIME_LIMIT = "time_limit"  # the real-time budget spent first (the best iterate so far)

    __str__ = str.__str__


@dataclass
class SolveResult:
    """Outcome of a solve.

    Attributes
    ----------
    preferences : list[Preference]
        Optimised preferences, one per agent (agent 0 is the robot), detached.
    objective : float
        ``sum_i sum_t D(P_i^t || Pbar_i^t)`` at the solution (smoothness included).
    max_violation : float
        Largest relative violation ``max(value / bound - 1, 0)`` over all constraints.
    converged : bool
        ``status == "converged"``.
    status : Status
        ``"converged"``, ``"infeasible"`` (the bound cannot be met), ``"max_iterations"``,
        ``"time_limit"``, ``"unconstrained"`` (ibr) or ``"failed"`` (non-finite values); a
        string given here is turned into its :class:`Status`.
    violations : dict[str, Tensor]
        Per-family relative violations (see :meth:`CouplingProblem.violation_report`).
    multipliers : Tensor (C,)
    penalty : float
    history : list[dict]
        One entry per outer iteration: objective, max_violation, penalty, inner iterations.
    iterations : int
        Outer iterations.
    inner_iterations : int
        Total inner (L-BFGS) iterations.
    evaluations : int
        Objective and gradient evaluations.
    seconds : float
        Wall time of the solve.
    message : str
    curvature : Tensor (T, B, B) or None
        The per-step BFGS inverse Hessians of the last inner solve (step-separable problems),
        for a warm start (:func:`~ergodic_dso.solvers.warm.shift_curvature`); ``None``
        otherwise.
    method : str
        The method that ran (a key of :data:`~ergodic_dso.SOLVERS`; what ``method="auto"``
        picked), set by :func:`~ergodic_dso.solve`; ``""`` for a solver called directly.
    """

    preferences: list[Preference]
    objective: float
    max_violation: float
    converged: bool
    status: Status
    violations: dict[str, Tensor]
    multipliers: Tensor
    penalty: float
    history: list[dict] = field(default_factory=list)
    iterations: int = 0
    inner_iterations: int = 0
    evaluations: int = 0
    seconds: float = 0.0
    message: str = ""
    curvature: Tensor | None = None
    method: str = ""

    def __post_init__(self) -> None:
        try:
            self.status = Status(self.status)
        except ValueError:
            allowed = ", ".join(repr(s.value) for s in Status)
            raise ValueError(
                f"status must be one of {allowed}, got {self.status!r}"
            ) from None

    @property
    def robot(self) -> Preference:
        """The robot's planned preference (agent 0)."""
        return self.preferences[0]

    def __repr__(self) -> str:
        return (
            f"SolveResult(status={self.status.value!r}, objective={self.objective:.6g}, "
            f"max_violation={self.max_violation:.3g}, iterations={self.iterations}, "
            f"inner_iterations={self.inner_iterations}, seconds={self.seconds:.3g})"
        )


def max_violation(violations: Mapping[str, Tensor]) -> float:
    """Largest entry of the per-family relative violations, 0 without any.

    With the aggregated constraint the per-step overlaps and wall masses may exceed their
    own bounds (only their weighted sum is constrained): the family ``"aggregate"``, when
    present, is the constraint solved and the only one counted.
    """
    fams = [violations["aggregate"]] if "aggregate" in violations else list(violations.values())
    return max((float(v.max()) for v in fams if v.numel()), default=0.0)


def build_result(
    preferences: list[Preference],
    objective: float,
    violations: dict[str, Tensor],
    multipliers: Tensor,
    *,
    status: Status | str,
    started: float | None = None,
    seconds: float = 0.0,
    penalty: float = 0.0,
    history: list[dict] | None = None,
    iterations: int = 0,
    inner_iterations: int = 0,
    evaluations: int = 0,
    message: str = "",
) -> SolveResult:
    """The :class:`SolveResult` of a solve: ``max_violation`` from ``violations``
    (:func:`max_violation`), ``converged`` from ``status``, ``seconds`` since ``started``
    (a :func:`time.perf_counter` reading) where given, else ``seconds``."""
    status = Status(status)
    return SolveResult(
        preferences=preferences,
        objective=objective,
        max_violation=max_violation(violations),
        converged=status is Status.CONVERGED,
        status=status,
        violations=violations,
        multipliers=multipliers,
        penalty=penalty,
        history=[] if history is None else history,
        iterations=iterations,
        inner_iterations=inner_iterations,
        evaluations=evaluations,
        seconds=seconds if started is None else time.perf_counter() - started,
        message=message,
    )


def result_from_state(
    problem: CouplingProblem, state: ProblemState, multipliers: Tensor, **named
) -> SolveResult:
    """:func:`build_result` at a problem state: its preferences (detached), its objective
    and the problem's violation report of them; ``named`` are the other fields
    (``status``, ``started``, ``penalty``, ...)."""
    prefs = [p.detach() for p in state.preferences]
    violations = problem.violation_report(prefs)
    return build_result(
        prefs, float(state.objective.detach()), violations, multipliers.detach(), **named
    )
