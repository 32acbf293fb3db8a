"""Tests of the shared-weight (trajectory) coupling solver
``ergodic_dso.solvers.trajectory_dual``."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from ergodic_dso.solvers.trajectory_dual import (
    TrajectoryWeightsProblem,
    TrajectoryWeightsResult,
    solve_trajectory_weights,
)


def _tables(X, h, pairs, extra=0.0):
    """Reference collision tables ``K_ij^s`` (float64) by the direct formula."""
    out = []
    for i, j in pairs:
        xi, xj = X[i].double(), X[j].double()
        var = (h[i].double() ** 2 + h[j].double() ** 2 + extra)[:, None, None]
        d = xi.shape[-1]
        sq = ((xi[:, :, None, :] - xj[:, None, :, :]) ** 2).sum(-1)
        out.append(torch.exp(-0.5 * sq / var) / (2 * math.pi * var) ** (d / 2))
    return out


def _overlaps(X, h, pairs, lws, extra=0.0):
    Ks = _tables(X, h, pairs, extra)
    w = [lw.double().exp() for lw in lws]
    return torch.stack(
        [torch.einsum("n,snm,m->s", w[i], K, w[j]) for (i, j), K in zip(pairs, Ks, strict=True)]
    )


def _scene(A=2, N=20, S=3, d=2, seed=0, frac=0.4, free=None, dtype=torch.float64, sep=0.0):
    """Agents whose sample clouds overlap; bounds at ``frac`` of the reference overlap."""
    g = torch.Generator().manual_seed(seed)
    steps = torch.arange(S, dtype=torch.float64)[:, None, None]
    X = []
    for a in range(A):  # trajectory samples: a start and a velocity each
        start = 0.5 * torch.randn(N, d, generator=g, dtype=torch.float64)
        vel = 0.1 * torch.randn(N, d, generator=g, dtype=torch.float64)
        X.append((start + steps * vel + sep * a).to(dtype))
    lr = []
    for _ in range(A):
        v = 0.3 * torch.randn(N, generator=g, dtype=torch.float64)
        lr.append((v - torch.logsumexp(v, 0)).to(dtype))
    h = [torch.full((S,), 0.3, dtype=dtype) for _ in range(A)]
    pairs = [(i, j) for i in range(A) for j in range(i + 1, A)]
    ov = _overlaps(X, h, pairs, lr)
    lb = torch.log(frac * ov).to(dtype)
    return TrajectoryWeightsProblem(
        particles=X, log_ref=lr, bandwidth=h, free=free or [True] * A, pairs=pairs, log_bounds=lb
    )


def _kl(w, r):
    return float(np.sum(w * (np.log(np.maximum(w, 1e-300)) - np.log(r))))


def _check_feasible(pr: TrajectoryWeightsProblem, res: TrajectoryWeightsResult, tol: float):
    ov = _overlaps(pr.particles, pr.bandwidth, pr.pairs, res.log_weights, pr.extra_var)
    ratio = ov / pr.log_bounds.double().exp()
    assert float(ratio.max()) <= 1 + tol
    exact = res.overlap_exact
    assert torch.allclose(res.overlaps.double()[exact], ratio[exact], rtol=1e-4, atol=1e-6)
    assert bool((res.overlaps.double()[~exact] >= ratio[~exact] - 1e-6).all())  # upper bounds


def test_one_free_agent_matches_scipy():
    """Convex case (KL + linear constraints): compare with SLSQP on the simplex."""
    pr = _scene(A=2, N=20, S=3, frac=0.5, free=[True, False])
    res = solve_trajectory_weights(pr, tol=1e-4)
    assert res.status == "converged"
    _check_feasible(pr, res, 1e-4)
    K = _tables(pr.particles, pr.bandwidth, pr.pairs)[0].numpy()  # (S, N, N)
    b = pr.log_bounds.exp().numpy()[0]
    wj = pr.log_ref[1].exp().numpy()
    c = np.einsum("snm,m->sn", K, wj) / b[:, None]  # (S, N): constraint c_s . w <= 1
    r = pr.log_ref[0].exp().numpy()
    cons = [
        {"type": "eq", "fun": lambda w: w.sum() - 1.0, "jac": lambda w: np.ones_like(w)},
        {"type": "ineq", "fun": lambda w: 1.0 - c @ w, "jac": lambda w: -c},
    ]
    opt = minimize(
        lambda w: _kl(w, r),
        r.copy(),
        jac=lambda w: np.log(np.maximum(w, 1e-300)) - np.log(r) + 1.0,
        bounds=[(1e-12, 1.0)] * len(r),
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert opt.success
    w = res.log_weights[0].exp().numpy()
    assert abs(res.objective - opt.fun) <= 1e-4 * max(1.0, opt.fun) + 1e-6
    assert np.abs(w - opt.x).sum() <= 5e-3
    assert torch.allclose(res.log_weights[1], pr.log_ref[1])  # the fixed agent is untouched


def _kkt_residual(pr, res):
    """``max_i || w_i - softmax(log r_i - sum_e mu_e g_e / weight) ||_1`` from first principles."""
    Ks = _tables(pr.particles, pr.bandwidth, pr.pairs)
    b = pr.log_bounds.double().exp()
    w = [lw.double().exp() for lw in res.log_weights]
    mu = res.multipliers.double()
    worst = 0.0
    for a in range(len(w)):
        if not pr.free[a]:
            continue
        field = torch.zeros_like(w[a])
        for p, ((i, j), K) in enumerate(zip(pr.pairs, Ks, strict=True)):
            Kt = K / b[p][:, None, None]
            if i == a:
                field += torch.einsum("s,snm,m->n", mu[p], Kt, w[j])
            elif j == a:
                field += torch.einsum("s,snm,n->m", mu[p], Kt, w[i])
        star = torch.softmax(pr.log_ref[a].double() - field / pr.weight, 0)
        worst = max(worst, float((w[a] - star).abs().sum()))
    return worst


@pytest.mark.parametrize("weight", [1.0, 5.0])
def test_two_free_agents_kkt_and_scipy(weight):
    pr = _scene(A=2, N=12, S=3, frac=0.4, seed=1)
    pr.weight = weight
    res = solve_trajectory_weights(pr, tol=1e-3, gtol=1e-4)
    assert res.status == "converged"
    _check_feasible(pr, res, 1e-3)
    assert _kkt_residual(pr, res) <= 1e-3
    ratio = res.overlaps.double()
    # complementarity: multipliers only on (nearly) active constraints
    assert float((res.multipliers.double() * (1 - ratio).clamp_min(0)).max()) <= 1e-3 * weight
    # a generic solve of the joint problem from several starts is not better
    K = [
        k.numpy() / pr.log_bounds.exp().numpy()[0][:, None, None]
        for k in _tables(pr.particles, pr.bandwidth, pr.pairs)
    ][0]
    r0, r1 = (lr.exp().numpy() for lr in pr.log_ref)
    N = len(r0)

    def f(z):
        return weight * (_kl(z[:N], r0) + _kl(z[N:], r1))

    cons = [
        {"type": "eq", "fun": lambda z: z[:N].sum() - 1.0},
        {"type": "eq", "fun": lambda z: z[N:].sum() - 1.0},
        {"type": "ineq", "fun": lambda z: 1.0 - np.einsum("n,snm,m->s", z[:N], K, z[N:])},
    ]
    rng = np.random.default_rng(0)
    best = math.inf
    for k in range(4):
        z0 = np.concatenate([r0, r1]) if k == 0 else rng.dirichlet(np.ones(2 * N))
        if k:
            z0[:N] /= z0[:N].sum()
            z0[N:] /= z0[N:].sum()
        opt = minimize(
            f,
            z0,
            bounds=[(1e-12, 1.0)] * (2 * N),
            constraints=cons,
            method="SLSQP",
            options={"ftol": 1e-12, "maxiter": 500},
        )
        viol = float(np.max(np.einsum("n,snm,m->s", opt.x[:N], K, opt.x[N:]))) - 1
        if opt.success and viol <= 1e-3:
            best = min(best, opt.fun)
    assert math.isfinite(best)
    assert res.objective <= best + 1e-3 * max(1.0, best)


def test_many_agents_feasible_and_kkt():
    pr = _scene(A=4, N=24, S=4, frac=0.7, seed=3, free=[True, True, False, True])
    res = solve_trajectory_weights(pr, tol=1e-3, gtol=1e-4)
    assert res.status == "converged"
    _check_feasible(pr, res, 1e-3)
    assert _kkt_residual(pr, res) <= 1e-3


def test_pruning_far_apart_returns_reference():
    pr = _scene(A=3, N=30, S=5, sep=100.0)
    pr.log_bounds = torch.full((3, 5), math.log(1e-6), dtype=torch.float64)
    res = solve_trajectory_weights(pr)
    assert res.status == "converged"
    assert res.objective == 0.0
    assert res.hot_blocks == 0
    assert res.max_violation == 0.0
    for lw, lr in zip(res.log_weights, pr.log_ref, strict=True):
        assert torch.allclose(lw.exp(), lr.exp(), atol=1e-8)
    assert bool((res.overlaps <= 1).all())
    _check_feasible(pr, res, 0.0)


def test_infeasible_bound_detected():
    pr = _scene(A=2, N=10, S=2, frac=0.4, free=[True, False])
    # one check time where both clouds collapse on one point: every kernel entry is the peak
    X0, X1 = pr.particles[0].clone(), pr.particles[1].clone()
    X0[1] = 0.0
    X1[1] = 0.0
    pr.particles = [X0, X1]
    res = solve_trajectory_weights(pr)
    assert res.status == "infeasible"
    assert res.iterations == 0
    # two free agents, all samples at one place (detected up front)
    pr2 = _scene(A=2, N=10, S=2, frac=0.4)
    pr2.particles = [X0, X1]
    assert solve_trajectory_weights(pr2).status == "infeasible"


def test_jointly_infeasible_detected():
    """Each check time alone is feasible, but no single weight vector meets all of them."""
    g = torch.Generator().manual_seed(0)
    N, S = 20, 3
    X = [torch.randn(S, N, 2, generator=g, dtype=torch.float64) * 0.5 for _ in range(2)]
    lr = [torch.full((N,), -math.log(N), dtype=torch.float64)] * 2
    h = [torch.full((S,), 0.3, dtype=torch.float64)] * 2
    pr = TrajectoryWeightsProblem(X, lr, h, [True, False], [(0, 1)], torch.zeros(1, S))
    ov = _overlaps(X, h, [(0, 1)], lr)
    K = _tables(X, h, [(0, 1)])[0]
    c = torch.einsum("snm,m->sn", K, lr[1].exp())
    # bounds between the per-step minimum and the minimax value over the simplex
    lo = float((c.amin(1) / ov[0]).max())
    pr.log_bounds = torch.log(max(lo * 1.05, 0.5) * ov)
    assert bool((c.amin(1) < pr.log_bounds.exp()[0]).all())  # each step alone is feasible
    res = solve_trajectory_weights(pr)
    assert res.status == "infeasible"
    assert res.max_violation > 1e-2


def _two_walls(ratio_a: float, ratio_b: float, ref: list[float]):
    """One free agent, four samples, two check times with a wall row each: samples 0 and 1
    graze the wall at check time 1 (``ratio_b`` of the bound each) and not much at 0
    (``ratio_a``), samples 2 and 3 the other way round. With ``a`` the weight on samples 0
    and 1, the rows read ``ratio_a a + ratio_b (1 - a) <= 1`` and ``ratio_b a + ratio_a (1 -
    a) <= 1``."""
    S, N, pw = 2, 4, 0.02
    mass = torch.tensor([[ratio_a, ratio_a, ratio_b, ratio_b],
                         [ratio_b, ratio_b, ratio_a, ratio_a]], dtype=torch.float64) * pw
    r = torch.tensor(ref, dtype=torch.float64)
    X = [torch.zeros(S, N, 2, dtype=torch.float64)]
    return TrajectoryWeightsProblem(
        X, [r.log()], [torch.full((S,), 0.3, dtype=torch.float64)], [True], [],
        torch.zeros(0, S, dtype=torch.float64), wall_mass=[mass], max_wall_mass=pw,
    )


def test_linearly_infeasible_rows_are_detected():
    """Each wall row alone can be met (its smallest entry is half the bound: not detected up
    front), both together cannot (``a >= 0.8`` and ``a <= 0.2``): "infeasible" in the first
    iteration."""
    pr = _two_walls(0.5, 3.0, [0.25] * 4)
    res = solve_trajectory_weights(pr, tol=1e-3)
    assert res.status == "infeasible"
    assert res.iterations == 1
    assert res.max_violation > 0.5  # (the best mixture violates a row by 3/4 at least)


def _two_wall_dual(ratio_b: float, ref: list[float]):
    """The dual of :func:`_two_walls`' rows (``ratio_a = 0.5``) and their matrix ``G``."""
    from ergodic_dso.solvers.trajectory_dual import _Dual

    G = torch.tensor([[0.5, 0.5, ratio_b, ratio_b], [ratio_b, ratio_b, 0.5, 0.5]],
                     dtype=torch.float64)
    ga = torch.tensor([[0, 1], [0, 1]])  # agent 0, and no second agent (index F = 1)
    gv = torch.zeros(2, 2, 4, dtype=torch.float64)
    gv[:, 0] = G
    base = torch.tensor(ref, dtype=torch.float64).log()[None]
    return _Dual(ga, gv, torch.ones(2, dtype=torch.float64), base, 0.0), G


@pytest.mark.parametrize("ratio_b, feasible", [(3.0, False), (1.6, False), (1.4, True)])
def test_dual_certificate_agrees_with_a_linear_program(ratio_b, feasible):
    """``_Dual.certified`` (the ascent passed the largest primal objective on the simplex)
    exactly when SciPy's ``linprog`` finds no weights with ``G w <= 1``; on the feasible
    rows the dual's optimum is the closed-form KL projection (strong duality), below the
    cap."""
    from scipy.optimize import linprog

    ref = [0.45, 0.45, 0.05, 0.05]
    dual, G = _two_wall_dual(ratio_b, ref)
    lp = linprog(np.zeros(4), A_ub=G.numpy(), b_ub=np.ones(2), A_eq=np.ones((1, 4)),
                 b_eq=[1.0], bounds=[(0, None)] * 4)
    assert (lp.status == 0) == feasible
    lam, _, _ = dual.solve(torch.zeros(2, dtype=torch.float64), 1e-12, max_newton=200)
    assert dual.certified == (not feasible)
    D = dual.evaluate(lam)[0]
    if feasible:
        # the reference (a = 0.9) projected onto the row ratio_b a + 0.5 (1 - a) <= 1
        a = min(0.9, 0.5 / (ratio_b - 0.5))
        want = a * math.log(a / 0.9) + (1 - a) * math.log((1 - a) / 0.1)
        assert D == pytest.approx(want, rel=1e-8) and D <= dual.cap
    else:
        assert D > dual.cap


@pytest.mark.parametrize("seed", [0, 1, 2, 98, 386])
def test_dual_certificate_never_fires_on_random_feasible_duals(seed):
    dual, lam0 = _random_dual(seed)
    lam, _, _ = dual.solve(lam0, 1e-9, max_newton=200)
    assert not dual.certified
    assert dual.evaluate(lam)[0] <= dual.cap


def test_linearly_feasible_rows_reach_the_closed_form():
    """The same rows with ``ratio_b = 1.4``: feasible for ``4/9 <= a <= 5/9``. From a
    reference with ``a = 0.9`` the optimum is its KL projection onto ``a = 5/9`` (the
    binding row), ``KL = a log(a / 0.9) + (1 - a) log((1 - a) / 0.1)``: the certificate
    never fires on a feasible problem."""
    pr = _two_walls(0.5, 1.4, [0.45, 0.45, 0.05, 0.05])
    res = solve_trajectory_weights(pr, tol=1e-6, gtol=1e-8)
    assert res.status == "converged"
    a = 5.0 / 9.0
    want = a * math.log(a / 0.9) + (1 - a) * math.log((1 - a) / 0.1)
    assert res.objective == pytest.approx(want, rel=1e-6)
    w = res.log_weights[0].double().exp()
    assert float(w[:2].sum()) == pytest.approx(a, rel=1e-6)


def test_wall_constraint():
    pr = _scene(A=2, N=16, S=3, frac=0.6, seed=4)
    mass = torch.zeros(3, 16, dtype=torch.float64)
    mass[:, :5] = 0.5  # five samples of agent 0 graze a wall
    pr.wall_mass = [mass, None]
    pr.max_wall_mass = 0.02
    res = solve_trajectory_weights(pr, tol=1e-3)
    assert res.status == "converged"
    w0 = res.log_weights[0].double().exp()
    assert float((mass @ w0).max()) <= 0.02 * (1 + 1e-3)
    assert torch.allclose(res.wall_ratio[0].double(), mass @ w0 / 0.02, rtol=1e-5)
    assert bool((res.wall_ratio[1] == 0).all())
    assert float(res.wall_multipliers.max()) > 0
    _check_feasible(pr, res, 1e-3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("d", [1, 2])
def test_dtypes_and_dimensions(dtype, d):
    pr = _scene(A=2, N=32, S=4, d=d, frac=0.5, seed=2, dtype=dtype)
    res = solve_trajectory_weights(pr, tol=1e-2)
    assert res.status == "converged"
    assert all(lw.dtype == dtype for lw in res.log_weights)
    assert res.overlaps.dtype == dtype
    for lw in res.log_weights:
        assert abs(float(torch.logsumexp(lw.double(), 0))) < 1e-5
    _check_feasible(pr, res, 1.2e-2)
    ref = solve_trajectory_weights(_scene(A=2, N=32, S=4, d=d, frac=0.5, seed=2))
    assert abs(res.objective - ref.objective) <= 2e-2 * max(ref.objective, 1e-3)


def test_warm_start_and_determinism():
    pr = _scene(A=2, N=20, S=3, frac=0.4, seed=5)
    a = solve_trajectory_weights(pr, tol=1e-3)
    b = solve_trajectory_weights(pr, tol=1e-3)
    assert all(torch.equal(x, y) for x, y in zip(a.log_weights, b.log_weights, strict=True))
    pr.log_init = a.log_weights
    c = solve_trajectory_weights(pr, tol=1e-3)
    assert c.status == "converged"
    assert c.iterations <= a.iterations
    assert abs(c.objective - a.objective) <= 1e-2 * a.objective


def _bad(**changes):
    pr = _scene(A=2, N=6, S=2)
    for k, v in changes.items():
        setattr(pr, k, v)
    return pr


@pytest.mark.parametrize(
    ("changes", "name"),
    [
        (
            {"particles": [torch.zeros(2, 6), torch.zeros(2, 6, 2, dtype=torch.float64)]},
            "particles",
        ),
        ({"particles": [torch.full((2, 6, 2), math.nan, dtype=torch.float64)] * 2}, "particles"),
        ({"log_ref": [torch.zeros(6, dtype=torch.float64)] * 2}, "log_ref"),
        ({"log_ref": [torch.zeros(5, dtype=torch.float64)] * 2}, "log_ref"),
        ({"bandwidth": [torch.zeros(2, dtype=torch.float64)] * 2}, "bandwidth"),
        ({"bandwidth": [torch.ones(3, dtype=torch.float64)] * 2}, "bandwidth"),
        ({"pairs": [(1, 0)]}, "pairs"),
        (
            {"pairs": [(0, 1), (0, 1)], "log_bounds": torch.zeros(2, 2, dtype=torch.float64)},
            "pairs",
        ),
        ({"free": [False, False]}, "pairs"),
        ({"log_bounds": torch.zeros(1, 3, dtype=torch.float64)}, "log_bounds"),
        ({"log_bounds": torch.full((1, 2), math.nan, dtype=torch.float64)}, "log_bounds"),
        ({"extra_var": -1.0}, "extra_var"),
        ({"max_wall_mass": 0.0}, "max_wall_mass"),
        ({"weight": 0.0}, "weight"),
        ({"wall_mass": [torch.full((2, 6), 2.0, dtype=torch.float64), None]}, "wall_mass"),
        ({"log_init": [torch.full((6,), -math.inf, dtype=torch.float64)] * 2}, "log_init"),
    ],
)
def test_bad_input_raises(changes, name):
    with pytest.raises(ValueError, match=name):
        solve_trajectory_weights(_bad(**changes))


def test_bad_solver_arguments():
    pr = _scene(A=2, N=6, S=2)
    with pytest.raises(ValueError, match="tol"):
        solve_trajectory_weights(pr, tol=0.0)
    with pytest.raises(ValueError, match="max_iter"):
        solve_trajectory_weights(pr, max_iter=0)


def _crossing(N=48, S=16, dtype=torch.float64, seed=0):
    """Two agents walking head-on past each other; bounds at half the largest prior overlap."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0.0, 5.0, S, dtype=torch.float64)
    X = []
    for a in range(2):
        start = torch.tensor([4.0 if a == 0 else -4.0, 0.0], dtype=torch.float64)
        u = -start / 4.0
        nrm = torch.stack([-u[1], u[0]])
        speed = 1.0 + 0.1 * torch.randn(N, 1, generator=g, dtype=torch.float64)
        lat = 0.3 * torch.randn(N, 1, generator=g, dtype=torch.float64) * (t / 5.0)[None, :]
        pos = start + (speed * t)[..., None] * u + lat[..., None] * nrm  # (N, S, 2)
        X.append(pos.transpose(0, 1).contiguous().to(dtype))
    lr = [torch.full((N,), -math.log(N), dtype=dtype)] * 2
    h = [torch.full((S,), 0.2, dtype=dtype)] * 2
    ov = _overlaps(X, h, [(0, 1)], lr)
    lb = torch.log(0.5 * ov.amax(1, keepdim=True)).expand(-1, S).contiguous().to(dtype)
    return TrajectoryWeightsProblem(X, lr, h, [True, True], [(0, 1)], lb)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cold_blocks_same_result_as_without(monkeypatch, dtype):
    """Blocks far below their bound are only checked; iterating on all of them agrees."""
    import ergodic_dso.solvers.trajectory_dual as td

    pr = _crossing(dtype=dtype)
    fast = solve_trajectory_weights(pr, tol=1e-3, gtol=1e-4)
    assert fast.info["cold_blocks"] > 0
    monkeypatch.setattr(td, "_HOT", 0.0)  # every candidate block is iterated on
    full = solve_trajectory_weights(pr, tol=1e-3, gtol=1e-4)
    assert full.info["cold_blocks"] == 0
    assert full.hot_blocks > fast.hot_blocks
    assert fast.status == full.status == "converged"
    _check_feasible(pr, fast, 1e-3)
    _check_feasible(pr, full, 1e-3)
    assert abs(fast.objective - full.objective) <= 2e-3 * full.objective
    for a, b in zip(fast.log_weights, full.log_weights, strict=True):
        assert float((a.double().exp() - b.double().exp()).abs().sum()) <= 2e-2
    assert _kkt_residual(pr, fast) <= 2e-3
    # where the pruned run reports bounds, they hold; where it is exact, both runs agree
    ex = fast.overlap_exact
    assert torch.allclose(fast.overlaps[ex].double(), full.overlaps[ex].double(), atol=1e-2)


def _random_dual(seed: int, E: int = 40, N: int = 16, tau: float = 0.5):
    """A random dual of the proximal subproblem and a start: two free agents, ``E``
    constraints (more than the ``N`` weights per agent) with peaked fields on one or both
    agents (``F`` = 2 marks no agent), right-hand sides that a random other weighting meets
    with a little slack (so the primal is feasible and the dual bounded), and a start with
    about 70 % of the multipliers at zero."""
    from ergodic_dso.solvers.trajectory_dual import _Dual

    g = torch.Generator().manual_seed(seed)
    F = 2
    ga = torch.randint(0, F + 1, (E, 2), generator=g)
    ga[:, 0] = torch.randint(0, F, (E,), generator=g)  # every constraint on some agent
    gv = torch.rand(E, 2, N, generator=g, dtype=torch.float64) ** 4 * 30.0
    gv[ga == F] = 0.0
    base = torch.log_softmax(torch.randn(F, N, generator=g, dtype=torch.float64), 1)
    w1 = torch.softmax(2.0 * torch.randn(F, N, generator=g, dtype=torch.float64), 1)
    wp = torch.cat([w1, torch.zeros(1, N, dtype=torch.float64)])
    rho = (gv * wp[ga]).sum((1, 2)) + 0.01
    lam0 = torch.rand(E, generator=g, dtype=torch.float64) * (torch.rand(E, generator=g) < 0.3)
    return _Dual(ga, gv, rho, base, tau), lam0


# seeds on which the projected Newton ascent without the bound-leaving refinement stalled
# (its line search found no ascent along the clamped step; projected gradient 12 to 28)
@pytest.mark.parametrize("seed", [98, 386])
def test_dual_subproblem_reaches_its_optimum(seed):
    """Projected Newton ascent on random duals from starts with most multipliers at zero
    (where a Newton step that pushes a zero multiplier below its bound, clamped, can point
    downhill): the projected gradient below the tolerance, and at least the dual value of an
    independent bound-constrained maximisation (SciPy's L-BFGS-B)."""
    dual, lam0 = _random_dual(seed)
    E = dual.rho.shape[0]
    lam, _, _ = dual.solve(lam0, 1e-9, max_newton=200)
    D, grad, _, _ = dual.evaluate(lam)
    pg = torch.where(lam > 0, grad, grad.clamp_min(0.0))
    assert float(pg.abs().max()) <= 1e-7

    def neg(x):
        Dx, gx, _, _ = dual.evaluate(torch.from_numpy(x))
        return -Dx, -gx.numpy()

    ref = minimize(neg, np.zeros(E), jac=True, method="L-BFGS-B", bounds=[(0, None)] * E,
                   options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 5000})
    assert D >= -ref.fun - 1e-9 * max(1.0, abs(ref.fun))


@pytest.mark.parametrize("rounds", [1, 2, 8])
def test_newton_step_and_its_set_have_one_length(monkeypatch, rounds):
    """However many solves the bound refinement may take (``_BOUND_ROUNDS``), the step it
    returns is the one solved on the set it returns (a step of the set before the last
    drop once failed in the line search on an ETH episode), and it ascends: ``g . step >
    0`` on that set."""
    import ergodic_dso.solvers.trajectory_dual as td

    monkeypatch.setattr(td, "_BOUND_ROUNDS", rounds)
    dropped = 0
    for seed in range(12):
        dual, lam0 = _random_dual(seed)
        D, g, _, w = dual.evaluate(lam0)
        idx0 = ((lam0 > 0) | (g > 0)).nonzero().squeeze(1)
        idx, step = dual._newton_step(idx0, lam0, g, w)
        assert idx.shape == step.shape
        dropped += idx0.numel() - idx.numel()
        assert float(g[idx] @ step) > 0
    if rounds > 1:
        assert dropped > 0  # the refinement ran


# ---------------------------------------------------------------- the compiled subproblem dual

def _dual_kernel():
    """The compiled twins (skips the test where numba, an optional dependency, is missing)."""
    return pytest.importorskip("ergodic_dso.solvers._trajectory_dual_numba")


def _compiled_solve(dual, lam0, dtol, max_newton=200):
    """The compiled twin on ``dual``'s arrays: ``(lam, log w', iterations, certified)``."""
    from ergodic_dso.solvers.trajectory_dual import _BOUND_ROUNDS, _LAM_CAP

    K = _dual_kernel()
    lam, lw, it, cert = K.dual_solve(dual.ga.numpy(), dual.gv.numpy(), dual.rho.numpy(),
                                     dual.base.numpy(), dual.t1, lam0.numpy(), dtol,
                                     max_newton, _LAM_CAP, _BOUND_ROUNDS)
    return torch.from_numpy(lam), torch.from_numpy(lw), it, cert


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 98, 386])
def test_compiled_dual_reaches_the_torch_dual_optimum(seed):
    """The compiled subproblem dual on random duals: its projected gradient below the
    tolerance, its dual value that of the torch class to 1e-10 (relative; a concave
    maximum, reached by both), and the primal weights of both within 1e-6."""
    dual, lam0 = _random_dual(seed)
    lam_t, lw_t, _ = dual.solve(lam0.clone(), 1e-9, max_newton=200)
    lam_c, lw_c, it, cert = _compiled_solve(dual, lam0, 1e-9)
    assert not cert and 0 < it <= 200
    assert torch.equal(lam0, _random_dual(seed)[1])  # the start is not written to
    D, grad, lw, _ = dual.evaluate(lam_c)
    pg = torch.where(lam_c > 0, grad, grad.clamp_min(0.0))
    assert float(pg.abs().max()) <= 1e-7
    assert torch.allclose(lw, lw_c, atol=1e-12)  # (its log w' is that of its multipliers)
    D_t = dual.evaluate(lam_t)[0]
    assert D == pytest.approx(D_t, rel=1e-10, abs=1e-12)
    assert torch.allclose(lw_c.exp(), lw_t.exp(), atol=1e-6)


@pytest.mark.parametrize("ratio_b, feasible", [(3.0, False), (1.6, False), (1.4, True)])
def test_compiled_dual_certificate_agrees(ratio_b, feasible):
    """The compiled twin proves the same rows infeasible as the torch class (and SciPy's
    linear program, :func:`test_dual_certificate_agrees_with_a_linear_program`)."""
    dual, _ = _two_wall_dual(ratio_b, [0.45, 0.45, 0.05, 0.05])
    lam, _, _, cert = _compiled_solve(dual, torch.zeros(2, dtype=torch.float64), 1e-12)
    assert cert == (not feasible)
    assert (dual.evaluate(lam)[0] > dual.cap) == (not feasible)


def _uneven(pr: TrajectoryWeightsProblem) -> TrajectoryWeightsProblem:
    """``pr`` with agent 0's first two thirds of its particles only (padded supports)."""
    n = 2 * pr.particles[0].shape[1] // 3
    lr0 = pr.log_ref[0][:n] - torch.logsumexp(pr.log_ref[0][:n], 0)
    return dataclasses.replace(pr, particles=[pr.particles[0][:, :n], *pr.particles[1:]],
                               log_ref=[lr0, *pr.log_ref[1:]])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("scene", ["crossing", "uneven", "four"])
def test_compiled_and_torch_backends_solve_alike(dtype, scene):
    """The whole solve with the compiled kernels (tables and subproblem duals) and with the
    torch operations: the same status, objectives within 1e-5 (relative), both within
    ``tol``, and weights within 1e-3 (l1) per agent; on agents of as many particles each
    and of different numbers (padded supports)."""
    _dual_kernel()
    if scene == "crossing":
        pr = _crossing(dtype=dtype)
    elif scene == "uneven":
        pr = _uneven(_crossing(dtype=dtype))
    else:
        pr = _scene(A=4, N=24, S=4, frac=0.7, seed=3, free=[True, True, False, True],
                    dtype=dtype)
    tol = 1e-3
    a = solve_trajectory_weights(pr, tol=tol, backend="numba")
    b = solve_trajectory_weights(pr, tol=tol, backend="torch")
    assert a.status == b.status == "converged"
    assert a.objective == pytest.approx(b.objective, rel=1e-5, abs=1e-8)
    assert a.max_violation <= tol and b.max_violation <= tol
    for la, lb in zip(a.log_weights, b.log_weights, strict=True):
        assert float((la.double().exp() - lb.double().exp()).abs().sum()) <= 1e-3
    # the same blocks pruned, iterated and left cold (the tables' largest entries, the
    # overlaps at the start), and the same overlaps where they are exact
    assert a.hot_blocks == b.hot_blocks and a.info["cold_blocks"] == b.info["cold_blocks"]
    assert torch.equal(a.overlap_exact, b.overlap_exact)
    ex = a.overlap_exact
    assert torch.allclose(a.overlaps[ex].double(), b.overlaps[ex].double(), rtol=1e-3,
                          atol=1e-6)


def test_bad_backend_is_named():
    from ergodic_dso.solvers.trajectory_dual import dual_backend

    pr = _scene()
    with pytest.raises(ValueError, match="backend must be one of"):
        solve_trajectory_weights(pr, backend="cuda")
    with pytest.raises(ValueError, match="runs on the CPU only"):
        dual_backend("numba", torch.device("meta"))
    assert dual_backend("auto", torch.device("meta")) is None  # (tensor operations there)
    assert dual_backend("torch", torch.device("cpu")) is None


@pytest.mark.parametrize("dtype, eps_exp", [(torch.float32, 1.5e-7), (torch.float64, 1e-15)])
def test_compiled_table_sweep_against_torch(dtype, eps_exp):
    """One compiled sweep per table (``build_blocks``): the entries ``exp(xa . ya)`` (0 at
    or below the floor and off the supports), the largest entry, the smallest on the
    supports and both products, against the float64 formula. An entry's relative error
    is at most that of its exponent, a dot product of ``D`` terms in the tables' dtype
    (``D u sum_k |x_k y_k|``, ``u`` the unit round-off), plus the fast exp's and the
    rounding of the entry (``u``); the products are float64 sums of those entries."""
    K = _dual_kernel()
    g = torch.Generator().manual_seed(7)
    B, N, D = 3, 37, 4  # (N not a multiple of 4: the partial sums' tail)
    xa = (torch.randn(B, N, D, generator=g, dtype=torch.float64) * 2.0).to(dtype)
    ya = (torch.randn(B, D, N, generator=g, dtype=torch.float64) * 2.0).to(dtype)
    xa[:, :, 0] = -3.0
    ya[:, 0, :] = 4.0  # exponents from about -50 to 20: some entries below the floor
    ya[0, 1, :] = 1.0  # (a column of ones, as in the augmented coordinates)
    xa[0, -5:, 1] = -math.inf  # rows off the support of agent i
    floor = -25.0
    si = torch.ones(B, N, dtype=torch.bool)
    si[0, -5:] = False
    sj = torch.rand(B, N, generator=g) > 0.2
    wi = torch.softmax(torch.randn(B, N, generator=g, dtype=torch.float64), 1)
    wj = torch.softmax(torch.randn(B, N, generator=g, dtype=torch.float64), 1)
    table = torch.empty(B, N, N, dtype=dtype)
    kmax, kmin = torch.empty(B, dtype=torch.float64), torch.empty(B, dtype=torch.float64)
    c, d = torch.empty(B, N, dtype=torch.float64), torch.empty(B, N, dtype=torch.float64)
    K.build_blocks(xa.numpy(), ya.numpy(), floor, wi.numpy(), wj.numpy(), si.numpy(),
                   sj.numpy(), table.numpy(), kmax.numpy(), kmin.numpy(), c.numpy(), d.numpy())
    e = torch.bmm(xa.double(), ya.double())
    want = torch.where(e > floor, e.exp(), torch.zeros_like(e))
    assert (want == 0).any() and (want > 0).any() and bool(torch.isfinite(want).all())
    T = table.double()
    near = (e - floor).abs() < 1e-3  # (where the exponent's rounding may cross the floor)
    assert torch.all(((T == 0) == (want == 0)) | near)
    u = torch.finfo(dtype).eps / 2
    size = torch.bmm(xa.double().abs().nan_to_num(posinf=0.0),
                     ya.double().abs().nan_to_num(posinf=0.0))
    bound = (D * u * size * 1.01 + eps_exp + u) * want
    ok = ~near & (want > 0)
    assert torch.all((T - want).abs()[ok] <= bound[ok])
    assert torch.allclose(kmax, T.amax((1, 2)), rtol=0, atol=0)
    mask = si[:, :, None] & sj[:, None, :]
    assert torch.equal(kmin, T.masked_fill(~mask, math.inf).amin((1, 2)))
    assert torch.allclose(c, torch.bmm(T, wj[:, :, None]).squeeze(2), rtol=1e-14, atol=0)
    assert torch.allclose(d, torch.bmm(wi[:, None, :], T).squeeze(1), rtol=1e-14, atol=0)
