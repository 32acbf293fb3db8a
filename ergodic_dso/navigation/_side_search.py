"""The passing-side search of the strategies: solves from several starts (the warm start,
one per passing basin, one per side's samples) and the choice among their results."""

from __future__ import annotations

import math

import numpy as np
import torch

from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.solvers import SolveResult, solve

__all__ = ["TIE_RTOL", "ZERO_LOG_WEIGHT", "best_result", "passing_record", "solve_on_samples"]

#: the log-weight of a sample left out of a side (finite: exp underflows to 0 in float32 and
#: float64, and differences of log-weights stay finite)
ZERO_LOG_WEIGHT = -1e4

#: objectives within this relative distance of the least are ties, which go to the earlier
#: start (the warm start, then right, left, yield: the keep-right convention): mirror-image
#: plans have equal objectives up to the solver's tolerance, and a tie broken by that would
#: flip with the CPU, or differ between the robot and a person planning the same encounter
TIE_RTOL = 0.02


def passing_record(chosen: str, tried: list[tuple[str, SolveResult]]) -> dict:
    """What the plan's diagnostics say of the passing-side search: the start chosen and what
    each start reached."""
    return {
        "chosen": chosen,
        "starts": {n: {"objective": r.objective, "max_violation": r.max_violation,
                       "status": r.status} for n, r in tried},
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
