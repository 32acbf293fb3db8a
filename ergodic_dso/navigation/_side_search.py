"""The passing-side search of the strategies: solves from several starts (the warm start,
one per passing basin, one per side's samples) and the choice among their results."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.solvers import SolveResult, solve

__all__ = [
    "TIE_RTOL",
    "ZERO_LOG_WEIGHT",
    "SideMemory",
    "best_result",
    "passing_record",
    "solve_on_samples",
]

#: the log-weight of a sample left out of a side (finite: exp underflows to 0 in float32 and
#: float64, and differences of log-weights stay finite)
ZERO_LOG_WEIGHT = -1e4

#: objectives within this relative distance of the least are ties, which go to the earlier
#: start (the warm start, then right, left, yield: the keep-right convention): mirror-image
#: plans have equal objectives up to the solver's tolerance, and a tie broken by that would
#: flip with the CPU, or differ between the robot and a person planning the same encounter
TIE_RTOL = 0.02


@dataclass
class SideMemory:
    """What a strategy remembers of its passing-side search between re-plans.

    Attributes
    ----------
    basin : str or None, the start the current plan descends from (``"right"``, ``"left"``,
        ``"yield"``, ``"prior"``; a re-plan from the warm start keeps it), ``None`` before
        the first plan
    since_check : int, re-plans since the last one that solved from another basin
    turn : int, how many such checks were made (the next check takes the other basins in
        turn)
    """

    basin: str | None = None
    since_check: int = 0
    turn: int = 0

    def due(self, every: int) -> bool:
        """Count a re-plan; whether it is the ``every``-th since the last check."""
        self.since_check += 1
        return self.since_check >= every

    def pick(self, names: list[str]) -> str | None:
        """The basin this check solves from: the names other than :attr:`basin`, in turn
        (``None`` if there is none); resets the count."""
        others = [n for n in names if n != self.basin]
        self.since_check = 0
        if not others:
            return None
        name = others[self.turn % len(others)]
        self.turn += 1
        return name

    def chose(self, name: str) -> None:
        """Record the start the plan came from (``"warm"`` keeps the basin)."""
        if name != "warm":
            self.basin = name


def passing_record(chosen: str, tried: list[tuple[str, SolveResult]]) -> dict:
    """What the plan's diagnostics say of the passing-side search: the start chosen and what
    each start reached (objective, relative violation, status, evaluations, solver
    seconds)."""
    return {
        "chosen": chosen,
        "starts": {n: {"objective": r.objective, "max_violation": r.max_violation,
                       "status": r.status, "evaluations": r.evaluations,
                       "seconds": r.seconds} for n, r in tried},
    }


def best_result(tried: list[tuple[str, SolveResult]], tol: float) -> tuple[str, SolveResult]:
    """The feasible result (relative violation at most ``tol``) of least objective, else the
    least violating one; ties (:data:`TIE_RTOL`) go to the earlier start."""
    feasible = [(n, r) for n, r in tried if r.max_violation <= tol and r.status != "failed"
                and np.isfinite(r.objective)]
    if not feasible:
        return min(tried, key=lambda item: item[1].max_violation)
    least = min(r.objective for _, r in feasible)
    # the first start within the tie margin of the least (the least itself qualifies)
    return next((n, r) for n, r in feasible if r.objective <= least + TIE_RTOL * (1.0 + abs(least)))


def solve_on_samples(problem: CouplingProblem, masks: dict, opts: dict) -> SolveResult:
    """Solve ``problem`` with each agent in ``masks`` restricted to its samples where the
    mask ``(N,)`` holds (the others weigh 0), by the trajectory-weight dual; the objective
    is the KL to the full prior (``+ T log(N / N_kept)`` per restricted agent). An agent left
    with fewer than two samples keeps them all."""
    init = list(problem.init)
    kept: dict[int, torch.Tensor] = {}
    for a, m in masks.items():
        if int(m.sum()) >= 2:
            idx = torch.nonzero(m).squeeze(-1)
            q = init[a]
            init[a] = ParticlePreference(q.particles[:, idx], q.log_weights[:, idx], q.bandwidth,
                                         validate=False, normalize=True)
            kept[a] = idx
    sub = problem.with_init(init)
    warm = opts.get("warm_start")
    if warm is not None:
        warm = [w if a not in kept else ParticlePreference(
            w.particles[:, kept[a]], w.log_weights[:, kept[a]], w.bandwidth, validate=False,
            normalize=True) for a, w in enumerate(warm)]
    res = solve(sub, method="trajectory-dual", **{**opts, "warm_start": warm})
    prefs = list(res.preferences)
    extra = 0.0
    for a, idx in kept.items():
        q = problem.init[a]
        lw = torch.full_like(q.log_weights, ZERO_LOG_WEIGHT)
        lw[:, idx] = prefs[a].log_weights
        prefs[a] = q.with_weights(lw, normalize=False)
        extra += problem.T * math.log(q.N / idx.numel())
    res.preferences = prefs
    res.objective = res.objective + extra
    return res
