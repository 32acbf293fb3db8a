"""``solve(problem, method="ibr")``: the iterative best response of earlier sample-based
work (DistNav), a baseline on particle problems.

Multiplicative weight updates ``w_i <- wbar_i exp(-beta sum_j K_ij w_j / b_ij)``, normalised,
agent by agent, with no constraint.

Reference: Sun, Baldini, Trautman, Murphey, *Move Beyond Trajectories: Distribution Space
Coupling for Crowd Navigation*, RSS 2021.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import torch
from torch import Tensor

from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.solvers.result import SolveResult, Status, build_result
from ergodic_dso.solvers.warm import init_for

__all__ = ["solve_ibr"]

_IBR_SKIP = 1e-7  # ibr leaves out steps whose scaled kernel entries all lie below this
_SKIP_MARGIN = 0.01  # nats below log(_IBR_SKIP) a box bound must lie to skip a pair unbuilt


def solve_ibr(
    problem: CouplingProblem,
    warm_start: Sequence[Preference] | SolveResult | None = None,
    n_iters: int = 20,
    beta: float = 1.0,
) -> SolveResult:
    """Multiplicative weights: ``log w_i = log wbar_i - beta sum_j (K_ij w_j) / b_ij``.

    Agents are updated in turn (Gauss-Seidel) from their reference weights ``wbar_i``, over
    the problem's pairs. The kernel ``K_ij`` is the overlap kernel of the problem; dividing
    by the bound makes ``beta`` dimensionless. Walls and the bounds as constraints are
    ignored. Each pair's ``(T, N, N)`` table is built once, into the problem's tables (the
    final violation report reuses it); the iteration reads float32 copies of it and of its
    transpose, so that every product is a row-vector product (``w^T K``, the fast form on
    the CPU), and skips the steps where every entry of ``K_ij / b_ij`` is below 1e-7. A
    pair whose bounding boxes keep every such entry below 1e-7 at every step
    (:func:`~ergodic_dso.problem.particles.box_log_kernel_bounds`) is skipped without its
    table; the report takes those pairs' violations, 0, from the same bound. The result
    holds the objective and that report (``SolveResult.violations``).
    """
    t0 = time.perf_counter()
    warm_prefs = warm_start.preferences if isinstance(warm_start, SolveResult) else warm_start
    prob = problem.with_init(init_for(problem, warm_prefs)) if warm_prefs else problem
    for i in prob.free_agents:
        if not isinstance(prob.init[i], ParticlePreference) or prob.modes[i] not in (
            "weights",
            "trajectory-weights",
        ):
            raise ValueError(
                "ibr needs every free agent to be particles with mode 'weights' or "
                "'trajectory-weights'"
            )
    prefs = list(prob.init)
    with torch.no_grad():
        # (T', N_j, N_i) tables and per-step scales (T', 1) such that the row-vector
        # products give sum_j K_ij w_j / b_ij: the cached table for the pair's second
        # agent, a transposed copy for its first, in float32 (the products are bounded by
        # memory traffic; entries in [0, 1], the costs to about 1e-7 relative). Steps where
        # every scaled entry is below _IBR_SKIP are left out: their cost, at most that, is
        # below the float32 resolution of an O(1) cost.
        kdt = torch.float32
        left: dict[int, list[tuple[Tensor, Tensor, Tensor, int]]] = {i: [] for i in range(prob.A)}
        # pairs whose bounding boxes keep every scaled entry below _IBR_SKIP at every step
        # are left out without building their tables
        far = [False] * len(prob.pairs)
        if prob.pairs:
            bound = prob.particle_tables.log_kernel_bounds(prefs, prob.pairs)
            lbs = prob.log_bounds.stacked(prob.pairs).double()
            far = ((bound - lbs) < math.log(_IBR_SKIP) - _SKIP_MARGIN).all(-1).tolist()
        for (i, j), skip in zip(prob.pairs, far, strict=True):
            if skip:
                continue
            lb = prob.log_bounds[(i, j)]
            # (T, N_i, N_j), largest entry 1 per step, kept in the problem's tables
            K, c = prob.particle_tables.kernel(i, j, prefs[i], prefs[j])
            scale = torch.exp(c - lb)
            steps = torch.nonzero(scale > _IBR_SKIP).squeeze(-1)
            if steps.numel() == 0:
                continue
            # (no float64 copy of the whole table on the way)
            K32 = K.to(kdt) if steps.numel() == K.shape[0] else K[steps].to(kdt)
            sc = scale[steps].unsqueeze(-1)
            left[j].append((K32, sc, steps, i))  # agent j's cost: w_i^T K_ij
            if i in prob.free_agents:  # agent i's: w_j^T K_ij^T
                left[i].append((K32.transpose(-1, -2).contiguous(), sc, steps, j))
        lw = {i: prefs[i].log_weights.clone() for i in range(prob.A)}
        ref = {i: prob.references[i].log_weights for i in prob.free_agents}
        stacked = _stacked(left, lw)
        for _ in range(n_iters):
            for i in prob.free_agents:
                cost = torch.zeros_like(lw[i])
                if stacked is not None and left[i]:
                    # every pair of agent i in one product: the tables stacked along their
                    # steps, the other agents' weights gathered from one (A, T, N) tensor
                    table, sc, steps, js = stacked[0][i]
                    wj = stacked[1][js, steps].exp().to(kdt).unsqueeze(-2)
                    prod = sc * (wj @ table).squeeze(-2).to(cost.dtype)
                    cost = cost.index_add(0, steps, prod)
                else:
                    for table, sc, steps, j in left[i]:
                        wj = lw[j][steps].exp().to(kdt).unsqueeze(-2)
                        prod = sc * (wj @ table).squeeze(-2).to(cost.dtype)
                        cost = cost.index_add(0, steps, prod)
                if prob.modes[i] == "trajectory-weights":
                    # one weight per trajectory: the cost summed over the steps
                    cost = cost.sum(0, keepdim=True).expand_as(cost)
                new = ref[i] - beta * cost
                lw[i] = new - torch.logsumexp(new, -1, keepdim=True)
                if stacked is not None:
                    stacked[1][i] = lw[i]
        out = [prefs[i].with_weights(lw[i]) if i in ref else prefs[i] for i in range(prob.A)]
        # the objective and the violation report only (no constraint vector: the report
        # leaves out the pairs the boxes certify, whose tables were never built)
        final = [p.detach() for p in prob.preferences(prob.variables(out))]
        objective = float(prob.evaluator.objective(final))
        violations = prob.violation_report(final)
    return build_result(
        final,
        objective,
        violations,
        torch.zeros(0, dtype=prob.dtype),
        status=Status.UNCONSTRAINED,
        started=t0,
        iterations=n_iters,
        evaluations=n_iters,
        message="iterative best response: constraints not enforced",
    )


def _stacked(
    left: dict[int, list[tuple[Tensor, Tensor, Tensor, int]]], lw: dict[int, Tensor]
) -> tuple[dict[int, tuple[Tensor, Tensor, Tensor, Tensor]], Tensor] | None:
    """Each agent's pair tables stacked along their steps, ``(S_i, N_j, N_i)`` with the
    scales ``(S_i, 1)``, the steps ``(S_i,)`` and the other agent of each row ``(S_i,)``, in
    the order of ``left[i]`` (so the costs add up in the same order as pair by pair), and
    every agent's log-weights as one ``(A, T, N)`` tensor; ``None`` when the agents' particle
    counts or step counts differ (then the pairs are taken one by one)."""
    shapes = {tuple(v.shape) for v in lw.values()}
    if len(shapes) != 1:
        return None
    per: dict[int, tuple[Tensor, Tensor, Tensor, Tensor]] = {}
    for i, rows in left.items():
        if not rows:
            continue
        per[i] = (
            torch.cat([r[0] for r in rows]),
            torch.cat([r[1] for r in rows]),
            torch.cat([r[2] for r in rows]),
            torch.cat([torch.full_like(r[2], r[3]) for r in rows]),
        )
    return per, torch.stack([lw[i] for i in range(len(lw))])
