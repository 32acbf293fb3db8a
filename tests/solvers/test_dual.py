"""Tests of the exact-dual SCP solver for weights-only particle problems (ergodic_dso.solvers.dual).

Reference answers: a one-dimensional dual solved by root finding (one free agent against a
fixed one: a convex problem with a closed-form primal), and the augmented Lagrangian solver
of ``ergodic_dso.solve`` run at tight settings.
"""

from __future__ import annotations

import math

import pytest
import torch
from scipy.optimize import brentq

import ergodic_dso as eds
from ergodic_dso.distributions.components import log_cross_kernel
from ergodic_dso.solvers.dual import release_workspace, solve_dual

F64 = torch.float64


def _crossing(A, N, T, seed=0, spread=0.4, h=0.15, d=2, dtype=F64, radius=1.0):
    """``A`` agents on a circle of ``radius``, all passing the centre mid-horizon; ``N``
    Gaussian samples of standard deviation ``spread`` around each mean."""
    g = torch.Generator().manual_seed(seed)
    prefs = []
    t = torch.linspace(0.3, 1.7, T, dtype=dtype)
    for a in range(A):
        ang = 2 * math.pi * a / A
        start = torch.zeros(d, dtype=dtype)
        start[0], start[-1] = math.cos(ang), math.sin(ang) if d > 1 else 0.0
        if d == 1:
            start[0] = 1.0 if a % 2 == 0 else -1.0
        mean = radius * start[None, :] * (1 - t[:, None])
        x = mean[:, None, :] + spread * torch.randn(T, N, d, generator=g, dtype=dtype)
        prefs.append(eds.ParticlePreference(x, None, h))
    return prefs


def _max_overlap(prefs):
    A = len(prefs)
    return max(
        float(eds.overlap(prefs[i], prefs[j]).max()) for i in range(A) for j in range(i + 1, A)
    )


def _al_tight(prob):
    return eds.solve(prob, tol=1e-7, ftol=1e-12, max_outer=60, max_inner=300, method="al")


def _kkt_residual(prob, res):
    """Largest L1 distance between each free agent's weights and the Gibbs weights
    ``v_i exp(-sum_p lam_p tilde K_p w_j)`` of the returned multipliers (``lam = mu / s``,
    ``mu`` in the AL convention), and the largest complementarity ``|lam (s - 1)|``."""
    width2 = 0.0 if prob.collision_width is None else prob.collision_width**2
    prefs = res.preferences
    T = prob.T
    P = len(prob.pairs)
    mu = res.multipliers[: P * T].reshape(P, T)
    fields = {i: torch.zeros(T, prefs[i].N, dtype=F64) for i in prob.free_agents}
    comp = 0.0
    for p, (i, j) in enumerate(prob.pairs):
        lk = log_cross_kernel(prefs[i].components(), prefs[j].components(), width2)
        K = torch.exp(lk - prob.log_bounds[(i, j)][:, None, None])
        wi, wj = prefs[i].weights, prefs[j].weights
        s = torch.einsum("tn,tnm,tm->t", wi, K, wj)
        lam = mu[p] / s
        comp = max(comp, float((lam * (s - 1.0)).abs().max()))
        if i in fields:
            fields[i] = fields[i] + lam[:, None] * torch.einsum("tnm,tm->tn", K, wj)
        if j in fields:
            fields[j] = fields[j] + lam[:, None] * torch.einsum("tnm,tn->tm", K, wi)
    if prob.walls is not None:
        mw = res.multipliers[P * T :].reshape(prob.A, T)
        cells = prob.walls.cells
        for i in prob.free_agents:
            q = prefs[i]
            s_ = q.bandwidth[:, None, None, None]
            lo = (cells[:, 0] - q.particles.unsqueeze(-2)) / s_
            hi = (cells[:, 1] - q.particles.unsqueeze(-2)) / s_
            m = (torch.special.ndtr(hi) - torch.special.ndtr(lo)).prod(-1).sum(-1)
            m = m / prob.max_wall_mass
            fields[i] = fields[i] + mw[i][:, None] * m
            comp = max(comp, float((mw[i] * ((q.weights * m).sum(-1) - 1.0)).abs().max()))
    worst = 0.0
    for i in prob.free_agents:
        lv = prob.references[i].log_weights
        gibbs = torch.softmax(lv - fields[i], -1)
        worst = max(worst, float((gibbs - prefs[i].weights).abs().sum(-1).max()))
    return worst, comp


# ---------------------------------------------------------------------------- exactness


def test_one_free_agent_matches_the_one_dimensional_dual():
    """One free agent against a fixed one, one step, d = 1: the problem is convex and its
    optimum is ``w = v exp(-lam c) / Z`` with ``c = tilde K w_fixed`` and ``lam`` the root of
    ``w(lam) . c = 1``. Solved to ``tol = gtol = 1e-11``: at 1e-12 the iteration's
    stationarity hovers between 1e-12 and 1e-8 (its rounding), and whether it meets 1e-12
    within 300 iterations depends on the CPU's (measured: torch's AVX2 kernels at iteration
    63, its default ones and the fused kernels not by 300); at 1e-11 all do (46 to 92)."""
    g = torch.Generator().manual_seed(3)
    x = 0.5 * torch.randn(1, 60, 1, generator=g, dtype=F64)
    y = 0.3 + 0.5 * torch.randn(1, 45, 1, generator=g, dtype=F64)
    lv = torch.log_softmax(0.3 * torch.randn(1, 60, generator=g, dtype=F64), -1)
    ly = torch.log_softmax(0.5 * torch.randn(1, 45, generator=g, dtype=F64), -1)
    free = eds.ParticlePreference(x, lv, 0.1)
    fixed = eds.ParticlePreference(y, ly, 0.2)
    prior = float(eds.overlap(free, fixed)[0])
    bound = 0.5 * prior
    prob = eds.CouplingProblem([free, fixed], max_overlap=bound, free=[True, False])
    res = solve_dual(prob, tol=1e-11, gtol=1e-11, dtype=F64, max_iter=300)
    assert res.status == "converged"
    # the exact optimum
    K = torch.exp(log_cross_kernel(free.components(), fixed.components()))[0] / bound
    c = K @ ly[0].exp()

    def excess(lam):
        return float((torch.softmax(lv[0] - lam * c, -1) * c).sum()) - 1.0

    lam = brentq(excess, 0.0, 1e3, xtol=1e-15, rtol=1e-15)
    w_exact = torch.softmax(lv[0] - lam * c, -1)
    w = res.preferences[0].weights[0]
    assert float((w - w_exact).abs().max()) < 1e-8
    kl_exact = float((w_exact * (w_exact.log() - lv[0])).sum())
    assert res.objective == pytest.approx(kl_exact, rel=1e-8, abs=1e-12)
    assert res.max_violation < 1e-10
    # the multiplier, in the augmented Lagrangian's convention lam * s (s = 1 when active)
    assert float(res.multipliers[0]) == pytest.approx(lam, rel=1e-6)
    # the fixed agent is returned untouched
    assert torch.equal(res.preferences[1].log_weights, fixed.log_weights)


@pytest.mark.parametrize("A, N, T, seed", [(2, 40, 3, 0), (3, 50, 3, 2)])
def test_free_agents_match_the_augmented_lagrangian(A, N, T, seed):
    """Two and three free agents: bound met, KKT residual small (one multiplier shared by
    the two agents of a pair), objective equal to the tight AL's and not worse."""
    parts = _crossing(A, N, T, seed)
    prob = eds.CouplingProblem(parts, max_overlap=0.4 * _max_overlap(parts))
    res = solve_dual(prob, tol=1e-8, dtype=F64, max_iter=500)
    assert res.status == "converged" and res.converged
    assert res.max_violation <= 1e-8
    stat, comp = _kkt_residual(prob, res)
    assert stat < 1e-4
    assert comp < 1e-6
    al = _al_tight(prob)
    assert al.converged
    # equal within 2e-5 (relative); not worse than the AL by more than its own slack
    assert res.objective == pytest.approx(al.objective, rel=2e-5)
    assert res.objective <= al.objective * (1 + 1e-5)


def test_reported_violations_and_objective_match_the_problem():
    """``objective``, ``violations``, ``max_violation`` and the multipliers' layout are the
    problem's own (as for method='al')."""
    parts = _crossing(3, 40, 4, seed=1)
    prob = eds.CouplingProblem(parts, max_overlap=0.5 * _max_overlap(parts))
    res = solve_dual(prob, tol=1e-3, dtype=F64)
    rep = prob.violation_report(res.preferences)
    assert set(res.violations) == set(rep)
    for k in rep:
        assert res.violations[k].shape == rep[k].shape
        torch.testing.assert_close(res.violations[k], rep[k], atol=1e-10, rtol=0)
    assert res.max_violation == pytest.approx(float(rep["overlap"].max()), abs=1e-10)
    with torch.no_grad():
        obj = float(prob.divergence_terms(res.preferences).sum())
        n_con = prob.evaluate(prob.variables(res.preferences)).constraints.numel()
    assert res.objective == pytest.approx(obj, rel=1e-12)
    assert res.multipliers.shape == (n_con,)
    assert bool((res.multipliers >= 0).all())
    assert res.evaluations >= res.iterations >= 1


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("kind", ["equal", "fixed", "unequal"])
def test_objective_is_the_problems_divergence_to_the_bit(kind, dtype):
    """The result's objective is the problem's own sum of divergences at its preferences to
    the bit, whether the result evaluates it for all free agents at once (equal particle
    counts) or agent by agent (unequal counts)."""
    parts = _crossing(3, 30, 4, seed=2, dtype=dtype)
    modes = None
    if kind == "fixed":
        modes = ["weights", "fixed", "weights"]
    elif kind == "unequal":
        q = parts[2]
        parts[2] = eds.ParticlePreference(q.particles[:, :22], None, 0.15)
    prob = eds.CouplingProblem(parts, optimize=modes, max_overlap=0.5 * _max_overlap(parts))
    res = solve_dual(prob, tol=1e-3)
    with torch.no_grad():
        assert res.objective == float(prob.divergence_terms(res.preferences).sum())
    assert res.objective > 0
    for i in prob.free_agents:  # the result's particle sets: the problem's, in its dtype
        p, q = res.preferences[i], prob.init[i]
        assert p.particles is not None and torch.equal(p.particles, q.particles)
        assert p.log_weights.shape == (q.T, q.N) and p.log_weights.dtype == dtype
        assert torch.equal(p.bandwidth, q.bandwidth) and p.bandwidth.dtype == dtype
        assert torch.allclose(p.weights.sum(-1), torch.ones(q.T, dtype=dtype))


# ---------------------------------------------------------------------- problem variants


def test_walls_are_met():
    """A wall between the agents' paths: its linear constraint holds, with the AL's
    objective, and the wall multipliers sit in the layout's wall rows."""
    parts = _crossing(2, 50, 3, seed=4, spread=0.35)
    walls = eds.Walls(torch.tensor([[[-0.2, 0.15], [0.2, 1.0]]], dtype=F64))
    prob = eds.CouplingProblem(
        parts, max_overlap=0.5 * _max_overlap(parts), walls=walls, max_wall_mass=0.05
    )
    prior_wall = float(prob.wall_masses(parts).max())
    assert prior_wall > 0.05  # the walls are active
    res = solve_dual(prob, tol=1e-8, dtype=F64, max_iter=500)
    assert res.converged
    rep = prob.violation_report(res.preferences)
    assert float(rep["wall"].max()) <= 1e-8
    assert float(rep["overlap"].max()) <= 1e-8
    P, T = len(prob.pairs), prob.T
    assert res.multipliers.shape == (P * T + prob.A * T,)
    assert float(res.multipliers[P * T :].max()) > 0  # some wall multiplier is positive
    stat, comp = _kkt_residual(prob, res)
    assert stat < 1e-4 and comp < 1e-6
    al = _al_tight(prob)
    assert res.objective == pytest.approx(al.objective, rel=2e-5)


def test_fixed_agent_and_pair_subset():
    """A fixed third agent, and constraints only on the listed pairs."""
    parts = _crossing(3, 40, 3, seed=5)
    bound = 0.4 * _max_overlap(parts)
    prob = eds.CouplingProblem(parts, max_overlap=bound, free=[True, True, False])
    res = solve_dual(prob, tol=1e-8, dtype=F64, max_iter=500)
    assert res.converged and res.max_violation <= 1e-8
    assert torch.equal(res.preferences[2].log_weights, parts[2].log_weights)
    al = _al_tight(prob)
    assert res.objective == pytest.approx(al.objective, rel=2e-5)
    # only pair (0, 1) constrained: the others may overlap as they like
    sub = eds.CouplingProblem(parts, max_overlap=bound, pairs=[(0, 1)])
    rs = solve_dual(sub, tol=1e-8, dtype=F64, max_iter=500)
    assert rs.converged and rs.violations["overlap"].shape == (1, prob.T)
    assert torch.equal(rs.preferences[2].log_weights, parts[2].log_weights)  # unconstrained
    full = eds.overlap(rs.preferences[0], rs.preferences[2])
    assert float(full.max()) > bound  # (0, 2) is not a constraint of this problem
    assert rs.objective == pytest.approx(_al_tight(sub).objective, rel=2e-5)


def test_unequal_particle_counts_and_unusable_particles():
    """Agents with different N (padded inside) and reference weights that are zero on
    some particles (they stay zero)."""
    a, b = _crossing(2, 40, 3, seed=6)
    lv = torch.log_softmax(
        torch.randn(3, 40, generator=torch.Generator().manual_seed(1), dtype=F64), -1
    )
    lv[:, :5] = -math.inf
    a = eds.ParticlePreference(a.particles, lv, a.bandwidth, normalize=True)
    b = eds.ParticlePreference(b.particles[:, :27], None, b.bandwidth)
    prob = eds.CouplingProblem([a, b], max_overlap=0.4 * _max_overlap([a, b]))
    res = solve_dual(prob, tol=1e-8, dtype=F64, max_iter=500)
    assert res.converged and res.max_violation <= 1e-8
    assert res.preferences[0].N == 40 and res.preferences[1].N == 27
    assert bool(torch.isneginf(res.preferences[0].log_weights[:, :5]).all())
    assert math.isfinite(res.objective)
    stat, comp = _kkt_residual(prob, res)
    assert stat < 1e-4 and comp < 1e-6


def test_unequal_particle_counts_in_float32():
    """The same with float32 tables and iteration (padding holds zero weights)."""
    a, b = _crossing(2, 40, 3, seed=6)
    b = eds.ParticlePreference(b.particles[:, :27], None, b.bandwidth)
    prob = eds.CouplingProblem([a, b], max_overlap=0.4 * _max_overlap([a, b]))
    r32 = solve_dual(prob, tol=1e-4)
    r64 = solve_dual(prob, tol=1e-4, dtype=F64)
    assert r32.converged and r32.max_violation <= 1e-4
    assert r32.objective == pytest.approx(r64.objective, rel=1e-4)


def test_inactive_problem_returns_the_prior():
    """A bound above every prior overlap: the reference weights are optimal, found by the
    check alone (one pass over the tables, no iteration)."""
    parts = _crossing(3, 30, 4, seed=7)
    prob = eds.CouplingProblem(parts, max_overlap=2.0 * _max_overlap(parts))
    res = solve_dual(prob)
    assert res.status == "converged"
    assert res.iterations == 0 and res.inner_iterations == 0
    assert res.evaluations == 1
    assert res.objective == 0.0 and res.max_violation == 0.0
    for p, q in zip(res.preferences, parts, strict=True):
        torch.testing.assert_close(p.log_weights, q.log_weights)
    assert float(res.multipliers.abs().max()) == 0.0


def test_infeasible_bound_names_the_pair_and_step():
    """At step 1 both agents sit on one point: every kernel entry exceeds the bound."""
    parts = _crossing(2, 20, 3, seed=8, spread=0.3)
    x0 = parts[0].particles.clone()
    x1 = parts[1].particles.clone()
    x0[1] = 0.0
    x1[1] = 0.01
    a = eds.ParticlePreference(x0, None, 0.1)
    b = eds.ParticlePreference(x1, None, 0.1)
    prob = eds.CouplingProblem([a, b], max_overlap=1.0)  # entries about 8 at step 1
    with pytest.raises(ValueError, match=r"agents \(0, 1\) at step 1"):
        solve_dual(prob)


def test_infeasible_against_a_fixed_agent():
    """With the partner fixed the least overlap is the smallest entry of its field ``tilde K
    w_j`` (not of the table): here some entries are far below the bound, yet every particle
    of the free agent overlaps the fixed agent's whole set more than it."""
    x = torch.tensor([[[-0.1], [0.1]]], dtype=F64)
    y = torch.tensor([[[-1.0], [0.0], [1.0]]], dtype=F64)
    free = eds.ParticlePreference(x, None, 0.2)
    fixed = eds.ParticlePreference(y, None, 0.2)
    K = torch.exp(log_cross_kernel(free.components(), fixed.components()))[0]
    field = K.mean(-1)
    bound = 0.9 * float(field.min())
    assert float(K.min()) < 0.1 * bound  # the entries alone would not tell
    prob = eds.CouplingProblem([free, fixed], max_overlap=bound, free=[True, False])
    with pytest.raises(ValueError, match=r"agents \(0, 1\) at step 0: agent 1 is fixed"):
        solve_dual(prob)


def test_jointly_infeasible_bounds_are_reported():
    """Each bound can be met alone, not both: a free agent with two particles, each next
    to one of two fixed agents. The solver stops with status 'infeasible'."""
    x = torch.tensor([[[-1.0], [1.0]]], dtype=F64)
    free = eds.ParticlePreference(x, None, 0.1)
    left = eds.ParticlePreference(torch.tensor([[[-1.0]]], dtype=F64), None, 0.1)
    right = eds.ParticlePreference(torch.tensor([[[1.0]]], dtype=F64), None, 0.1)
    near = float(eds.overlap(eds.ParticlePreference(x[:, :1], None, 0.1), left)[0])
    prob = eds.CouplingProblem(
        [free, left, right], max_overlap=0.3 * near, free=[True, False, False]
    )
    res = solve_dual(prob, tol=1e-4, max_iter=200)
    assert res.status == "infeasible" and not res.converged
    assert "step" in res.message
    assert res.evaluations < 60
    assert res.max_violation > 0.1


def test_infeasible_wall_names_the_agent():
    parts = _crossing(2, 20, 2, seed=9, spread=0.05, radius=0.0)
    walls = eds.Walls(torch.tensor([[[-1.0, -1.0], [1.0, 1.0]]], dtype=F64))
    prob = eds.CouplingProblem(parts, max_overlap=1e3, walls=walls, max_wall_mass=0.1)
    with pytest.raises(ValueError, match="wall bound for agent 0 at step 0"):
        solve_dual(prob)


# ----------------------------------------------------------------------- numerics, speed


def test_float32_agrees_with_float64():
    """Tables and iteration in float32 (the default) against float64, tol 1e-4: both meet
    the bound and their objectives agree to 1e-4 (relative)."""
    parts = _crossing(3, 80, 5, seed=10)
    prob = eds.CouplingProblem(parts, max_overlap=0.4 * _max_overlap(parts))
    r32 = solve_dual(prob, tol=1e-4)
    r64 = solve_dual(prob, tol=1e-4, dtype=F64)
    assert r32.converged and r64.converged
    assert r32.max_violation <= 1e-4 and r64.max_violation <= 1e-4
    assert r32.objective == pytest.approx(r64.objective, rel=1e-4)
    for p, q in zip(r32.preferences, r64.preferences, strict=True):
        assert p.dtype == F64  # the result has the problem's dtype
        assert float((p.weights - q.weights).abs().sum(-1).max()) < 1e-2


def test_float32_problem():
    parts = _crossing(2, 40, 3, seed=11, dtype=torch.float32)
    prob = eds.CouplingProblem(parts, max_overlap=0.4 * _max_overlap(parts))
    res = solve_dual(prob, tol=1e-4)
    assert res.converged and res.max_violation <= 1e-4
    assert res.preferences[0].dtype == torch.float32


def test_warm_start_needs_fewer_passes():
    """A solve warm-started (weights and multipliers) from the solution of a nearby
    problem needs fewer passes than a cold one, and reaches the same objective."""
    parts = _crossing(3, 60, 4, seed=12)
    bound = 0.4 * _max_overlap(parts)
    first = solve_dual(eds.CouplingProblem(parts, max_overlap=bound), tol=1e-6, dtype=F64)
    near = eds.CouplingProblem(parts, max_overlap=0.97 * bound)
    cold = solve_dual(near, tol=1e-6, dtype=F64)
    warm = solve_dual(near, warm_start=first, tol=1e-6, dtype=F64)
    assert cold.converged and warm.converged
    assert warm.evaluations < cold.evaluations
    assert warm.objective == pytest.approx(cold.objective, rel=1e-4)
    # the AL's multipliers are accepted too (same layout and convention)
    al = _al_tight(near)
    from_al = solve_dual(near, warm_start=al, tol=1e-6, dtype=F64)
    assert from_al.converged and from_al.evaluations < cold.evaluations


def test_result_warm_starts_the_augmented_lagrangian():
    """Same multiplier layout and convention: the AL started from this solver's result
    stays there."""
    parts = _crossing(2, 40, 3, seed=0)
    prob = eds.CouplingProblem(parts, max_overlap=0.4 * _max_overlap(parts))
    res = solve_dual(prob, tol=1e-8, dtype=F64, max_iter=500)
    al = eds.solve(
        prob, method="al", warm_start=res, tol=1e-6, ftol=1e-10, max_outer=20, max_inner=100
    )
    assert al.converged
    assert al.objective == pytest.approx(res.objective, rel=1e-5)
    assert al.evaluations < _al_tight(prob).evaluations


def test_unconstrained_agent_returns_to_its_reference():
    """A free agent in no constrained pair keeps (or, warm-started, gets back) its
    reference weights, the optimum of its KL."""
    parts = _crossing(3, 30, 3, seed=16)
    prob = eds.CouplingProblem(parts, max_overlap=0.4 * _max_overlap(parts), pairs=[(0, 1)])
    g = torch.Generator().manual_seed(0)
    warm = [p.with_weights(torch.randn(p.T, p.N, generator=g, dtype=F64)) for p in parts]
    res = solve_dual(prob, warm_start=warm, tol=1e-8, gtol=1e-6, dtype=F64, max_iter=500)
    assert res.converged
    torch.testing.assert_close(res.preferences[2].log_weights, parts[2].log_weights)
    cold = solve_dual(prob, tol=1e-8, gtol=1e-6, dtype=F64, max_iter=500)
    assert res.objective == pytest.approx(cold.objective, rel=1e-8)


def test_release_workspace():
    parts = _crossing(2, 30, 3, seed=13)
    prob = eds.CouplingProblem(parts, max_overlap=0.5 * _max_overlap(parts))
    a = solve_dual(prob)
    release_workspace()
    b = solve_dual(prob)
    assert a.objective == b.objective


# ------------------------------------------------------------------------------ bad input


def _small_problem(**kw):
    parts = _crossing(2, 20, 2, seed=14)
    return eds.CouplingProblem(parts, max_overlap=0.5 * _max_overlap(parts), **kw)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(divergence="ergodic"), "divergence"),
        (dict(smoothness=0.1), "smoothness"),
        (dict(aggregate=True), "aggregate"),
        (dict(optimize=["weights+positions", "weights"]), r"optimize\[0\]"),
    ],
)
def test_unsupported_problems(kw, match):
    with pytest.raises(ValueError, match=match):
        solve_dual(_small_problem(**kw))


def test_non_particle_agent():
    parts = _crossing(2, 20, 2, seed=15)
    gauss = eds.GaussianPreference(parts[1].mean(), parts[1].covariance())
    prob = eds.CouplingProblem([parts[0], gauss], max_overlap=0.1)
    with pytest.raises(ValueError, match=r"init\[1\] must be a ParticlePreference"):
        solve_dual(prob)
    with pytest.raises(ValueError, match="problem must be a CouplingProblem"):
        solve_dual(parts)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(tol=0.0), "tol"),
        (dict(tol="1e-3"), "tol"),
        (dict(max_iter=0), "max_iter"),
        (dict(dtype=torch.float16), "dtype"),
        (dict(tau=0.0), "tau"),
        (dict(gtol=-1.0), "gtol"),
        (dict(penalty=-1.0), "penalty"),
        (dict(max_newton=0), "max_newton"),
        (dict(multipliers=torch.zeros(5, dtype=F64)), "multipliers must hold 2"),
        (dict(multipliers=[0.0] * 2), "multipliers must be a Tensor"),
        (dict(warm_start=[]), "warm_start must hold 2"),
    ],
)
def test_bad_options(kw, match):
    with pytest.raises(ValueError, match=match):
        solve_dual(_small_problem(), **kw)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_closed_loop_dual_subproblems_are_solved(monkeypatch, backend):
    """The first 2.5 s of the per-step case study with ``dsc-particle`` (robot and person
    reweighted, walls, float32): every Newton solve of a subproblem's dual with several
    constraints per step ends with its projected gradient at most its tolerance
    (recomputed in float64 from the returned weights and multipliers) before
    ``max_newton``, with the torch kernels and with the fused ones. The dual values of
    these subproblems cancel to about 1e-3 while their terms are of order 1, so an
    acceptance test relative to the value alone rejected Newton steps whose gain (about
    1e-8) lay below float32 rounding, and 10 identical steps followed (measured: plans 1 to
    7 each had such a solve); the slack is now relative to the terms. With the old test
    this fails (checked)."""
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.navigation.simulation import SimulationConfig, simulate
    from ergodic_dso.solvers.dual import _fused, _loop

    if backend == "numba" and _fused.kernels() is None:
        pytest.skip("numba is not installed")
    if backend == "torch":  # the solver's default picks numba where it is installed
        monkeypatch.setattr(_fused, "kernels", lambda: None)
    calls = []
    inner = _loop._subproblem

    def recorded(tb, lay, st, vprev, opts):
        c, d, s = st.c.double(), st.d.double(), st.s.double()
        dual_tol = torch.tensor([max(_loop._DUAL_REL * vprev[t], 0.1 * opts.tol) for t in st.steps])
        lt, steps = inner(tb, lay, st, vprev, opts)
        if lay.E == 1:  # (the single-constraint dual has no line search)
            return lt, steps
        assert tb.fused == (backend == "numba")
        N = c.shape[1]
        src = torch.cat([c, d, lay.cx.double(), lay.mw.double(), c.new_zeros(1, N)])
        G = src[lay.gsrc]  # (F*Tl, S, N)
        nE = lay.Tl * lay.E
        r = 1.0 + lay.both.double() * torch.zeros(nE, dtype=F64).index_copy(0, lay.flatpos, s)
        lam = torch.zeros(nE, dtype=F64).index_copy(0, lay.flatpos, st.lam.double())
        m = (G * lt.double().exp().unsqueeze(1)).sum(-1)  # (F*Tl, S)
        grad = (
            torch.zeros(nE + 1, dtype=F64).index_add_(0, lay.gcon.reshape(-1), m.reshape(-1))[:-1]
            - r
        )
        pg = grad * ((lam > 0) | (grad > 0))
        pg_t = pg.abs().view(lay.Tl, lay.E).amax(-1)
        calls.append((steps, opts.max_newton, float((pg_t / dual_tol.double()).max())))
        return lt, steps

    from ergodic_dso.navigation.strategies import PlannerConfig

    monkeypatch.setattr(_loop, "_subproblem", recorded)
    # the Python loop calls _subproblem (the compiled one makes the same calls to the bit:
    # tests/solvers/test_fused.py)
    monkeypatch.setattr(_loop, "COMPILED_LOOP", False)
    # the per-step problem (motion=False): what method="dual" solves
    ep = simulate(
        bottleneck(),
        "dsc-particle",
        "cooperative",
        SimulationConfig(max_time=2.5),
        PlannerConfig(motion=False),
    )
    assert len(ep.plans) >= 5 and len(calls) >= 10
    assert all(s < mx for s, mx, _ in calls), [c for c in calls if c[0] >= c[1]]
    # the float32 weights give the gradient to about 1e-5: 5 % of the smallest tolerance
    assert max(q for _, _, q in calls) <= 1.05, max(calls, key=lambda c: c[2])
    assert all(p.diagnostics["status"] == "converged" for p in ep.plans)
