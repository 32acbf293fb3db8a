"""Real-time behaviour of the augmented Lagrangian on Gaussian planning problems.

* ``solve(..., time_limit=...)`` is an honest real-time budget: past it the solve returns
  status ``"time_limit"`` (not converged) at the best iterate met at the end of an inner
  solve (the feasible one of least objective, else the least violating one), with the
  numbers of that iterate; a generous limit changes nothing. ``max_evaluations`` is the
  same budget in evaluations: never exceeded, the best iterate, nothing changed when it
  suffices.
* The KKT stopping rule: a converged solve meets stationarity ``|grad f + J^T lam|_inf <=
  gtol`` at the returned multipliers and the complementarity gap ``|lam^T g| <= ftol (1 +
  |f|)``, or stopped on the settled objective; either way near the optimum.
* :class:`~ergodic_dso.solvers.quasi_newton.BlockBFGS` in NumPy (the CPU path) is its torch
  arithmetic.
"""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
import torch

import ergodic_dso as eds
from ergodic_dso.solvers import warm
from ergodic_dso.solvers.al import step_blocks
from ergodic_dso.solvers.quasi_newton import BlockBFGS

F64 = torch.float64


def door_problem(T: int = 12) -> eds.CouplingProblem:
    """Two agents head-on through a 1 m door in a wall at ``x = 0`` (both spreads free)."""
    dt, speed = 0.2, 1.0
    starts = [torch.tensor([-1.2, 0.0], dtype=F64), torch.tensor([1.2, 0.05], dtype=F64)]
    goals = [torch.tensor([2.5, 0.0], dtype=F64), torch.tensor([-2.5, 0.05], dtype=F64)]
    priors = [
        eds.GaussianPreference.straight_line(s, g, speed, dt, T, std=0.3, diffusion=0.02)
        for s, g in zip(starts, goals, strict=True)
    ]
    walls = torch.tensor(
        [[[-0.2, -3.0], [0.2, -0.5]], [[-0.2, 0.5], [0.2, 3.0]]], dtype=F64
    )
    return eds.CouplingProblem(
        priors,
        collision_probability=0.01,
        radius=[0.3, 0.3],
        walls=walls,
        max_wall_mass=0.01,
    )


OPTIONS = dict(tol=1e-2, ftol=1e-4, gtol=1e-5, max_outer=8, max_inner=30)


def test_generous_time_limit_changes_nothing():
    problem = door_problem()
    free = eds.solve(problem, **OPTIONS)
    timed = eds.solve(problem, time_limit=3600.0, **OPTIONS)
    assert timed.status == free.status
    assert timed.objective == free.objective
    assert timed.evaluations == free.evaluations
    torch.testing.assert_close(timed.multipliers, free.multipliers, rtol=0, atol=0)


def test_expired_time_limit_returns_first_inner_end_point():
    problem = door_problem()
    res = eds.solve(problem, time_limit=0.0, **OPTIONS)
    assert res.status == "time_limit" and not res.converged
    assert res.iterations == 1 and res.inner_iterations == 1
    assert "time limit" in res.message
    # the numbers are those of the returned preferences
    report = problem.violation_report(res.preferences)
    assert res.max_violation == pytest.approx(max(float(v.max()) for v in report.values()))
    assert res.objective == pytest.approx(res.history[0]["objective"], rel=1e-12)


class _Clock:
    """A fake ``time.perf_counter`` advancing by one per call: a deterministic budget."""

    def __init__(self) -> None:
        self.ticks = itertools.count()

    def __call__(self) -> float:
        return float(next(self.ticks))


@pytest.mark.parametrize("fraction", [0.2, 0.4, 0.6, 0.8])
def test_time_limit_returns_best_iterate(monkeypatch, fraction):
    """The returned iterate is the feasible inner end point of least objective (else the
    least violating one), whatever the last one was. The budgets are fractions of the
    clock's ticks in the whole solve (how many depends on the iterates)."""
    problem = door_problem()
    options = dict(OPTIONS, ftol=0.0, gtol=0.0)
    clock = _Clock()
    monkeypatch.setattr(time, "perf_counter", clock)
    eds.solve(problem, time_limit=1e12, **options)  # (a limit never reached: same ticks)
    budget = int(fraction * clock())
    monkeypatch.setattr(time, "perf_counter", _Clock())
    res = eds.solve(problem, time_limit=float(budget), **options)
    assert res.status == "time_limit" and not res.converged
    hist = res.history
    feasible = [h for h in hist if h["max_violation"] <= OPTIONS["tol"]]
    if feasible:
        want = min(feasible, key=lambda h: h["objective"])
        assert res.objective == pytest.approx(want["objective"], rel=1e-12)
        assert res.max_violation <= OPTIONS["tol"] + 1e-12
    else:
        want = min(hist, key=lambda h: h["max_violation"])
        assert res.objective == pytest.approx(want["objective"], rel=1e-12)


def test_generous_evaluation_budget_changes_nothing():
    problem = door_problem()
    free = eds.solve(problem, **OPTIONS)
    budgeted = eds.solve(problem, max_evaluations=free.evaluations, **OPTIONS)
    assert budgeted.status == free.status
    assert budgeted.objective == free.objective
    assert budgeted.evaluations == free.evaluations
    torch.testing.assert_close(budgeted.multipliers, free.multipliers, rtol=0, atol=0)


@pytest.mark.parametrize("budget", [1, 7, 30, 45, 90])
def test_evaluation_budget_is_never_exceeded_and_returns_the_best_iterate(budget):
    """``max_evaluations``: the solve spends at most the budget, stops before it converges
    (the door problem needs more than 90 evaluations), and returns the feasible inner end
    point of least objective (else the least violating one), its numbers those of the
    returned preferences; the same budget gives the same iterate twice."""
    problem = door_problem()
    opts = dict(OPTIONS, ftol=0.0, gtol=0.0)
    res = eds.solve(problem, max_evaluations=budget, **opts)
    assert res.evaluations <= budget
    assert res.status == "max_iterations" and not res.converged
    assert "evaluation budget" in res.message
    hist = res.history
    if hist:
        feasible = [h for h in hist if h["max_violation"] <= OPTIONS["tol"]]
        want = (min(feasible, key=lambda h: h["objective"]) if feasible
                else min(hist, key=lambda h: h["max_violation"]))
        assert res.objective == pytest.approx(want["objective"], rel=1e-12)
    report = problem.violation_report(res.preferences)
    assert res.max_violation == pytest.approx(max(float(v.max()) for v in report.values()))
    again = eds.solve(problem, max_evaluations=budget, **opts)
    assert again.objective == res.objective and again.evaluations == res.evaluations


def test_kkt_stopping_rule():
    """A converged solve stopped on the settled objective or on the KKT conditions:
    stationarity of the Lagrangian at the returned multipliers and a complementarity gap
    ``|lam^T g|`` within ``ftol (1 + |f|)``; either way near the optimum."""
    problem = door_problem()
    opts = dict(OPTIONS, max_inner=200, max_outer=30)
    res = eds.solve(problem, **opts)
    assert res.converged and res.max_violation <= opts["tol"]
    x = torch.cat([v.detach().reshape(-1) for v in problem.variables(res.preferences)])
    state, vjp = problem.evaluate_vjp(x)
    lam = res.multipliers
    g = state.constraints.detach()
    f = float(state.objective)
    scale = opts["ftol"] * (1 + abs(f))
    h = res.history
    settled = len(h) > 1 and abs(h[-1]["objective"] - h[-2]["objective"]) <= scale
    kkt = float(vjp(1.0, lam).abs().max()) <= opts["gtol"] * (1 + 1e-6) and abs(
        float(lam @ g)
    ) <= scale
    assert settled or kkt or h[-1]["inner_iterations"] <= 1
    tight = eds.solve(problem, **dict(opts, tol=1e-6, ftol=1e-12, gtol=1e-9))
    assert res.objective == pytest.approx(tight.objective, rel=10 * opts["ftol"])


def test_block_bfgs_numpy_equals_torch():
    T, B = 9, 6
    index = torch.arange(T * B).reshape(B, T).T.contiguous()
    fast, ref = BlockBFGS(index), BlockBFGS(index)
    ref._np = False  # the torch arithmetic
    g = torch.Generator().manual_seed(0)
    for k in range(15):
        s = torch.randn(T * B, generator=g, dtype=F64)
        y = 2.0 * s + 0.5 * torch.randn(T * B, generator=g, dtype=F64)
        if k == 2:
            s[index[3]] = 0.0  # a block that did not move: no update there
        if k == 5:
            y[index[1]] = -s[index[1]]  # negative curvature: skipped
        ys = float(s @ y)
        fast.push(s, y, ys)
        ref.push(s, y, ys)
        v = torch.randn(T * B, generator=g, dtype=F64)
        torch.testing.assert_close(fast.direction(v), ref.direction(v), rtol=1e-13, atol=1e-13)
    assert isinstance(fast.H, np.ndarray)
    np.testing.assert_allclose(fast.H, ref.H.numpy(), rtol=1e-13, atol=1e-13)
    assert fast.started.tolist() == ref.started.tolist()


def _perturbed_prefs(prefs, steps, amount=0.3):
    """Gaussian preferences with the means of ``steps`` moved by ``amount`` (m)."""
    out = []
    for p in prefs:
        m = p.mean().clone()
        m[steps] += amount
        out.append(eds.GaussianPreference(m, p.covariance(), validate=False))
    return out


def test_shift_curvature():
    H = torch.arange(4 * 9, dtype=F64).reshape(4, 3, 3)
    out = eds.solvers.shift_curvature(H)
    assert out.shape == H.shape
    torch.testing.assert_close(out[:3], H[1:])
    torch.testing.assert_close(out[3], H[3])
    assert eds.solvers.shift_curvature(None) is None
    assert eds.solvers.shift_curvature(H, 0) is H


def test_select_warm_takes_each_step_from_the_better_candidate():
    """Two warm starts, each the solution spoiled on half of the steps: the assembled warm
    start is the solution on every step (with its multipliers and curvature)."""

    problem = door_problem()
    res = eds.solve(problem, **dict(OPTIONS, max_inner=200, max_outer=30))
    assert res.converged
    T = problem.T
    early, late = list(range(T // 2)), list(range(T // 2, T))
    prob = problem.with_init(res.preferences)
    shapes = [v.shape for v in prob.variables()]
    blocks = step_blocks(prob, shapes)
    # per-step curvature blocks that tell the steps apart, (t + 1) I at step t (whether the
    # solve ended with a quasi-Newton model depends on its last iterates, not checked here)
    B = int(blocks.shape[-1])
    good_H = torch.arange(1, T + 1, dtype=F64)[:, None, None] * torch.eye(B, dtype=F64)
    junk_lam = torch.zeros_like(res.multipliers)
    junk_H = torch.eye(B, dtype=F64).expand_as(good_H).clone()
    a = warm.WarmStart(_perturbed_prefs(res.preferences, early), res.multipliers, good_H)
    b = warm.WarmStart(_perturbed_prefs(res.preferences, late), res.multipliers, good_H)
    x, lam, H, used = warm.select_warm(prob, [a, b], blocks, 1.0)
    want = torch.cat([v.detach().reshape(-1) for v in prob.variables(res.preferences)])
    torch.testing.assert_close(x, want, rtol=0, atol=1e-12)
    assert used == 2
    # multipliers and curvature travel with the step's variables
    c = warm.WarmStart(_perturbed_prefs(res.preferences, list(range(T))), junk_lam, junk_H)
    d = warm.WarmStart(res.preferences, res.multipliers, good_H)
    x, lam, H, _ = warm.select_warm(prob, [c, d], blocks, 1.0)
    torch.testing.assert_close(x, want, rtol=0, atol=1e-12)
    torch.testing.assert_close(lam, res.multipliers, rtol=0, atol=0)
    torch.testing.assert_close(H, good_H, rtol=0, atol=0)


def test_receding_candidates_and_warm_solve():
    problem = door_problem()
    res = eds.solve(problem, **OPTIONS)
    cands = eds.solvers.receding_candidates(res, problem.T)
    assert len(cands) == 2
    shifted, same = cands
    torch.testing.assert_close(shifted.preferences[0].mean()[:-1], res.preferences[0].mean()[1:])
    want = eds.shift_multipliers(res.multipliers, problem.T)
    torch.testing.assert_close(shifted.multipliers, want)
    assert same.preferences[0] is res.preferences[0]
    # re-planning the same problem: the unshifted candidate is its solution
    again = eds.solve(problem, candidates=cands, **OPTIONS)
    assert again.converged
    assert again.evaluations < res.evaluations
    assert again.objective == pytest.approx(res.objective, rel=1e-3)
    with pytest.raises(ValueError, match="candidates"):
        eds.solve(problem, candidates=cands, multipliers=res.multipliers, **OPTIONS)


def test_closed_loop_door_plans_meet_the_bound():
    """The first 8.6 s of the per-step bottleneck case study with ``dsc-gaussian``: every plan meets
    the collision and wall bounds to ``tol``. At the re-plan of 8.2 s (call 41) the
    augmented Lagrangian used to stall: a violation of 3.3 %, between ``tol`` and
    ``PENALTY_FLOOR tol``, with inner solves of one step that no longer moved and a penalty
    that never grew, so it stopped at ``max_outer`` unconverged (measured: 8 outer
    iterations, 91 evaluations). Raising the penalty when the inner solve stalls
    (``STALL_PENALTY``) converges there in 4 (measured: 101 evaluations); with it off this
    test fails (checked)."""
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.navigation.simulation import SimulationConfig, simulate
    from ergodic_dso.navigation.strategies import PlannerConfig

    # the per-step problem (motion=False), where the stall was found
    planner = PlannerConfig(motion=False)
    ep = simulate(bottleneck(), "dsc-gaussian", "cooperative", SimulationConfig(max_time=8.6),
                  planner)
    tol = planner.tol
    statuses = [p.diagnostics["status"] for p in ep.plans]
    violations = [p.diagnostics["max_violation"] for p in ep.plans]
    assert len(ep.plans) >= 42
    assert max(violations) <= tol, (max(violations), statuses)
    assert all(s == "converged" for s in statuses), statuses
