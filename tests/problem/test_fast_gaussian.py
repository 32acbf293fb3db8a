"""The fast Gaussian planning path gives the numbers of the per-agent evaluation.

* :meth:`CouplingProblem.evaluate` stacks all-Gaussian problems (all agents ``(A, T, ...)``,
  all pairs ``(P, T, ...)``, closed forms in 2-D); :meth:`CouplingProblem.evaluate_loop` is
  the agent-by-agent evaluation. Objective, constraints and gradients agree to
  ``1e-10`` in float64 (measured: ``3e-14``) on random problems with walls, fixed agents,
  ``"mean"`` agents, trajectory points, pair subsets, the aggregated constraint and another
  divergence, in ``d = 1, 2, 3``.
* :meth:`CouplingProblem.evaluate_vjp` (the solver's evaluation: derivatives written out in
  2-D, in NumPy on the CPU or in torch) equals autograd through the per-agent evaluation to
  ``1e-10``; float32 against float64 within the stated tolerances.
* The sparse Genz cubature of :func:`~ergodic_dso.measures.walls.wall_mass` equals the dense one it
  replaced (copied below) to ``1e-12``, values and gradients.
* :class:`~ergodic_dso.solvers.al._LBFGSMemory` is the two-loop recursion of
  ``torch.optim.LBFGS`` in compact form; :class:`~ergodic_dso.solvers.al._BlockBFGS` (one BFGS
  matrix per time step) gathers each step's variables, minimises a separable quadratic far
  faster than L-BFGS and reaches the plan L-BFGS reaches.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import ergodic_dso as eds
from ergodic_dso.measures._boxes import legendre as _legendre
from ergodic_dso.measures._boxes import ndtr_diff as _ndtr_diff
from ergodic_dso.solvers.al import _LBFGSMemory

F64 = torch.float64
EXACT = 1e-10  # stacked against per-agent evaluation, float64 (measured <= 3e-14)
# float32 against float64 on the same problems (measured: objective 2e-7 relative,
# constraints 1.3e-5 (a wall constraint is the mass / 0.01), gradients 5e-7 relative to
# their largest entry)
F32_OBJ_RTOL = 2e-6
F32_G_ATOL = 1e-4
F32_GRAD_RTOL = 1e-5


def _random_gaussian(T: int, d: int, g: torch.Generator, shift: float, diagonal: bool = False):
    m = 0.5 * torch.randn(T, d, generator=g, dtype=F64) + shift
    A = torch.randn(T, d, d, generator=g, dtype=F64)
    C = 0.3 * (0.4 * A @ A.mT / d + 0.6 * torch.eye(d, dtype=F64))
    if diagonal:
        C = torch.diag_embed(torch.diagonal(C, dim1=-2, dim2=-1))
    return m, C


def make_problem(
    d: int,
    modes: list[str],
    seed: int = 0,
    walls: bool = True,
    pairs=None,
    aggregate: bool = False,
    width: float | None = 0.2,
    trajectory_wall_std: float | None = None,
    smoothness: float = 0.0,
    divergence: str = "kl",
    diagonal_priors: bool = False,
    dtype: torch.dtype = F64,
    T: int = 7,
) -> eds.CouplingProblem:
    """Random Gaussian priors and warm starts (correlated covariances), two wall boxes."""
    g = torch.Generator().manual_seed(seed)
    A = len(modes)
    priors, init = [], []
    for a in range(A):
        m, C = _random_gaussian(T, d, g, 0.3 * a, diagonal_priors and a % 2 == 1)
        priors.append(eds.GaussianPreference(m.to(dtype), C.to(dtype)))
    for a in range(A):
        m, C = _random_gaussian(T, d, g, 0.3 * a)
        init.append(eds.GaussianPreference(m.to(dtype), C.to(dtype)))
    boxes = torch.tensor(
        [
            [[-0.3] * d, [0.2] * d],
            [[0.4] + [-1.0] * (d - 1), [0.9] + [0.5] * (d - 1)],
        ],
        dtype=dtype,
    )
    return eds.CouplingProblem(
        priors,
        init=init,
        optimize=modes,
        max_overlap=0.05,
        walls=boxes if walls else None,
        max_wall_mass=0.01,
        pairs=pairs,
        aggregate=aggregate,
        collision_width=width,
        trajectory_wall_std=trajectory_wall_std,
        smoothness=smoothness,
        divergence=divergence,
    )


CASES = {
    "mean+cov": dict(modes=["mean+cov"] * 2),
    "mixed-smooth": dict(modes=["mean+cov", "mean", "fixed"], smoothness=0.3),
    "points-pairs": dict(
        modes=["mean", "fixed", "mean+cov", "mean"],
        trajectory_wall_std=0.05,
        pairs=[(0, 1), (1, 2), (0, 3)],
    ),
    "diagonal-dirac": dict(
        modes=["mean", "fixed", "mean+cov", "mean"], diagonal_priors=True, width=None
    ),
    "aggregate": dict(modes=["mean+cov"] * 3, aggregate=True),
    "fixed-no-walls": dict(modes=["fixed", "mean+cov", "fixed"], walls=False),
    "ergodic": dict(modes=["mean+cov", "mean"], divergence="ergodic"),
    "single": dict(modes=["mean+cov"]),
}


def _perturbed(problem, seed: int):
    g = torch.Generator().manual_seed(seed)
    v = problem.variables()
    with torch.no_grad():
        for x in v:
            x.add_(0.2 * torch.randn(x.shape, generator=g, dtype=F64).to(x.dtype))
    return v


def _value_and_grad(problem, variables, method):
    state = method(variables)
    g = state.constraints
    w = torch.linspace(0.5, 1.5, g.numel(), dtype=g.dtype)
    grads = torch.autograd.grad(state.objective + (w * g).sum(), variables, allow_unused=True)
    grads = [torch.zeros_like(v) if x is None else x for v, x in zip(variables, grads, strict=True)]
    return state, grads


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("seed", [0, 1])
def test_stacked_equals_per_agent(case, d, seed):
    problem = make_problem(d, seed=seed, **CASES[case])
    assert problem.gaussian_stacked
    v1 = _perturbed(problem, seed + 10)
    v2 = [x.detach().clone().requires_grad_(True) for x in v1]
    s1, g1 = _value_and_grad(problem, v1, problem.evaluate)
    s2, g2 = _value_and_grad(problem, v2, problem.evaluate_loop)
    torch.testing.assert_close(s1.objective, s2.objective, rtol=0, atol=EXACT)
    assert s1.constraints.shape == s2.constraints.shape
    torch.testing.assert_close(s1.constraints, s2.constraints, rtol=0, atol=EXACT)
    for a, b in zip(g1, g2, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=EXACT)
    for p, q in zip(s1.preferences, s2.preferences, strict=True):
        torch.testing.assert_close(p.mean(), q.mean(), rtol=0, atol=EXACT)
        torch.testing.assert_close(p.covariance(), q.covariance(), rtol=0, atol=EXACT)
        torch.testing.assert_close(p.cholesky, q.cholesky, rtol=0, atol=EXACT)
    # the preference-based methods (stacked for Gaussians) against their loops
    prefs = [p.detach() for p in s1.preferences]
    if problem.pairs:
        torch.testing.assert_close(
            problem.pair_log_overlaps(prefs),
            problem.evaluator.pair_log_overlaps_loop(prefs),
            rtol=0,
            atol=EXACT,
        )
    if problem.walls is not None:
        torch.testing.assert_close(
            problem.wall_masses(prefs),
            problem.evaluator.wall_masses_loop(prefs),
            rtol=0,
            atol=EXACT,
        )


@pytest.mark.parametrize("case", ["mean+cov", "mixed-smooth", "points-pairs", "aggregate"])
def test_float32_close_to_float64(case):
    p64 = make_problem(2, **CASES[case])
    p32 = make_problem(2, dtype=torch.float32, **CASES[case])
    v64 = _perturbed(p64, 5)
    v32 = [x.detach().float().requires_grad_(True) for x in v64]
    s64, g64 = _value_and_grad(p64, v64, p64.evaluate)
    s32, g32 = _value_and_grad(p32, v32, p32.evaluate)
    assert s32.objective.dtype == torch.float32
    obj = float(s64.objective.detach())
    assert abs(float(s32.objective.detach()) - obj) <= F32_OBJ_RTOL * max(abs(obj), 1.0)
    torch.testing.assert_close(s32.constraints.double(), s64.constraints, rtol=0, atol=F32_G_ATOL)
    for a, b in zip(g32, g64, strict=True):
        scale = float(b.abs().max())
        assert float((a.double() - b).abs().max()) <= F32_GRAD_RTOL * max(scale, 1.0)


def test_stacked_problem_alias_and_with_init():
    from ergodic_dso.solvers.batched import StackedProblem

    base = make_problem(2, **CASES["mixed-smooth"])
    alias = StackedProblem(
        base.priors,
        init=base.init,
        optimize=base.modes,
        max_overlap=0.05,
        walls=base.walls,
        collision_width=0.2,
        smoothness=0.3,
    )
    assert alias.stacked and alias.gaussian_stacked
    v = base.variables()
    with torch.no_grad():
        a, b = base.evaluate(v), alias.evaluate(v)
    torch.testing.assert_close(a.objective, b.objective, rtol=0, atol=EXACT)
    torch.testing.assert_close(a.constraints, b.constraints, rtol=0, atol=EXACT)
    # a warm start keeps the reference constants and gives the same numbers as a fresh problem
    warm = [p.detach() for p in a.preferences]
    again = base.with_init(warm)
    fresh = make_problem(2, **CASES["mixed-smooth"])
    fresh = fresh.with_init(warm)
    with torch.no_grad():
        x, y = again.evaluate(again.variables()), fresh.evaluate(fresh.variables())
    torch.testing.assert_close(x.objective, y.objective, rtol=0, atol=EXACT)
    torch.testing.assert_close(x.constraints, y.constraints, rtol=0, atol=EXACT)


# -- walls ---------------------------------------------------------------------------------


def _dense_box_mass_full(means, chol, cells, nodes=24):
    """The dense Genz cubature that :func:`ergodic_dso.measures._genz.box_mass_full` replaced
    (every point against every cell), copied as it was, as the reference."""
    B, d = means.shape
    dtype, device = means.dtype, means.device
    if d == 1:
        u = torch.zeros(1, 0, dtype=dtype, device=device)
        qw = torch.ones(1, dtype=dtype, device=device)
    else:
        x1, w1 = _legendre(nodes, dtype, device)
        grids = torch.meshgrid(*([x1] * (d - 1)), indexing="ij")
        u = torch.stack([g.reshape(-1) for g in grids], -1)
        wg = torch.meshgrid(*([w1] * (d - 1)), indexing="ij")
        qw = torch.stack([g.reshape(-1) for g in wg], -1).prod(-1)
    eps = torch.finfo(dtype).eps
    diag = torch.diagonal(chol, dim1=-2, dim2=-1)
    lo = (cells[:, 0, None, :] - means[None]).unsqueeze(2)
    hi = (cells[:, 1, None, :] - means[None]).unsqueeze(2)
    prob = None
    zs = []
    for k in range(d):
        shift = sum(chol[None, :, None, k, j] * zs[j] for j in range(k)) if k else 0.0
        a = (lo[..., k] - shift) / diag[None, :, None, k]
        b = (hi[..., k] - shift) / diag[None, :, None, k]
        mass = _ndtr_diff(a, b)
        prob = mass if prob is None else prob * mass
        if k < d - 1:
            p = (torch.special.ndtr(a) + u[None, None, :, k] * mass).clamp(eps, 1 - eps)
            zs.append(torch.special.ndtri(p))
    return (prob * qw).sum(-1).sum(0)


def _dense_box_mass_corners(means, chol, cells):
    """The 2-D corner-CDF box mass (:class:`~ergodic_dso.measures._gauss2.Bvn2`) of every
    point against every cell, none left out."""
    from ergodic_dso.measures._gauss2 import Bvn2

    B, R = means.shape[0], cells.shape[0]
    b = torch.arange(B).repeat_interleave(R)
    r = torch.arange(R).repeat(B)
    mass = Bvn2.apply(means[b, 0], means[b, 1], chol[b, 0, 0], chol[b, 1, 0], chol[b, 1, 1],
                      cells[r])
    return torch.zeros(B, dtype=means.dtype).index_add(0, b, mass)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sparse_box_mass_equals_dense(d, seed):
    """Values and gradients of wall_mass against the dense evaluation of the same method
    (the corner CDFs in 2-D, the cubature in 3-D), with cells near and far (left out by the
    sparse one) and strongly correlated spreads."""
    g = torch.Generator().manual_seed(seed)
    T = 12
    mean = (2.0 * torch.randn(T, d, generator=g, dtype=F64)).requires_grad_(True)
    A = torch.randn(T, d, d, generator=g, dtype=F64)
    cov = (0.2 * (A @ A.mT + 0.05 * torch.eye(d, dtype=F64))).requires_grad_(True)
    lo = torch.rand(4, d, generator=g, dtype=F64) * 6 - 3
    boxes = torch.stack([lo, lo + 0.2 + torch.rand(4, d, generator=g, dtype=F64)], 1)
    walls = eds.Walls(boxes)
    got = eds.wall_mass(eds.GaussianPreference(mean, cov, validate=False), walls)
    L = torch.linalg.cholesky(cov)
    dense = _dense_box_mass_corners if d == 2 else _dense_box_mass_full
    want = dense(mean, L, walls.cells)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    w = torch.linspace(1.0, 2.0, T, dtype=F64)
    ga = torch.autograd.grad((w * got).sum(), (mean, cov))
    gb = torch.autograd.grad((w * want).sum(), (mean, cov))
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


def test_genz_gradient_matches_finite_differences():
    """The written-out gradient of the 2-D cubature (``_Genz2``) by gradcheck."""
    from ergodic_dso.measures._gauss2 import box_mass_chol2 as _box_mass_chol2

    g = torch.Generator().manual_seed(3)
    B = 6
    m0, m1 = (torch.randn(B, generator=g, dtype=F64) * 0.5 for _ in range(2))
    l0 = torch.rand(B, generator=g, dtype=F64) + 0.3
    l1 = torch.randn(B, generator=g, dtype=F64) * 0.4
    l2 = torch.rand(B, generator=g, dtype=F64) + 0.3
    cells = torch.tensor(
        [[[-0.2, -0.5], [0.3, 0.4]], [[0.5, -1.0], [1.5, 0.2]]], dtype=F64
    )
    inputs = tuple(x.requires_grad_(True) for x in (m0, m1, l0, l1, l2))
    assert torch.autograd.gradcheck(
        lambda *a: _box_mass_chol2(*a, cells), inputs, eps=1e-6, atol=1e-7
    )


def test_walls_cells_are_cached_but_not_shared():
    boxes = torch.tensor(
        [[[-1.0, -1.0], [0.0, 1.0]], [[-0.5, 0.0], [1.0, 2.0]]], dtype=F64
    )
    a, b = eds.Walls(boxes), eds.Walls(boxes.clone())
    torch.testing.assert_close(a.cells, b.cells)
    a.cells.add_(1.0)  # one Walls' cells are its own
    assert not torch.equal(a.cells, eds.Walls(boxes).cells)
    torch.testing.assert_close(b.cells, eds.Walls(boxes).cells)


# -- solver --------------------------------------------------------------------------------


def _two_loop(S, Y, g):
    q = -g.clone()
    al = [0.0] * len(S)
    ro = [1.0 / float(y.dot(s)) for s, y in zip(S, Y, strict=True)]
    for k in range(len(S) - 1, -1, -1):
        al[k] = float(S[k].dot(q)) * ro[k]
        q -= al[k] * Y[k]
    r = q * float(S[-1].dot(Y[-1]) / Y[-1].dot(Y[-1]))
    for k in range(len(S)):
        be = float(Y[k].dot(r)) * ro[k]
        r += S[k] * (al[k] - be)
    return r


def test_compact_lbfgs_memory_is_the_two_loop_recursion():
    torch.manual_seed(0)
    n, m = 30, 5
    A = torch.randn(n, n, dtype=F64)
    H = A @ A.T + n * torch.eye(n, dtype=F64)
    mem = _LBFGSMemory(m)
    S, Y = [], []
    for _ in range(12):  # the ring buffer wraps around twice
        s = torch.randn(n, dtype=F64)
        y = H @ s + 0.1 * torch.randn(n, dtype=F64)
        mem.push(s, y, float(s.dot(y)))
        S, Y = (S + [s])[-m:], (Y + [y])[-m:]
        g = torch.randn(n, dtype=F64)
        want = _two_loop(S, Y, g)
        torch.testing.assert_close(mem.direction(g), want, rtol=1e-10, atol=1e-12)
    mem.reset()
    g = torch.randn(n, dtype=F64)
    torch.testing.assert_close(mem.direction(g), -g)


def test_closed_loop_settings_solve():
    """The bench's closed-loop problem shape: solved, feasible, warm start cheaper."""
    g = torch.Generator().manual_seed(0)
    T = 25
    priors = []
    for a, (start, goal) in enumerate((([-2.0, 0.05], [2.0, 0.0]), ([2.0, 0.0], [-2.0, 0.0]))):
        priors.append(
            eds.GaussianPreference.straight_line(
                torch.tensor(start, dtype=F64), torch.tensor(goal, dtype=F64),
                1.0 + 0.2 * a, 0.2, T, std=0.3, diffusion=0.02,
            )
        )
    del g
    bound = 0.25 * float(eds.overlap(priors[0], priors[1]).max())
    problem = eds.CouplingProblem(priors, max_overlap=bound)
    opts = {"tol": 1e-2, "ftol": 1e-4, "gtol": 1e-5, "max_outer": 8, "max_inner": 30}
    cold = eds.solve(problem, **opts)
    assert cold.converged and cold.max_violation <= 1e-2
    warm = eds.solve(problem, warm_start=cold, **opts)
    assert warm.converged and warm.evaluations < cold.evaluations
    assert abs(warm.objective - cold.objective) <= 1e-3 * abs(cold.objective)
    assert math.isfinite(warm.objective) and np.isfinite(warm.multipliers.numpy()).all()


#: the written-out 2-D evaluation's paths (the ``use_path`` fixture of conftest.py)
EVALUATION_PATHS = ["fused", "numpy", "torch"]


@pytest.mark.parametrize("path", EVALUATION_PATHS)
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("case", list(CASES))
def test_evaluate_vjp_equals_autograd(case, d, path, use_path):
    """The vector-Jacobian product of evaluate_vjp (written out in 2-D with the KL: fused,
    in NumPy or in torch; autograd otherwise) against autograd through the per-agent
    evaluation."""
    problem = make_problem(d, seed=3, **CASES[case])
    fused = use_path(problem, path)
    v = _perturbed(problem, 4)
    shapes = problem.variable_shapes()
    assert shapes == [x.shape for x in v]
    x = torch.cat([t.detach().reshape(-1) for t in v])
    state, vjp = problem.evaluate_vjp(x)
    ref = problem.evaluate_loop(v)
    torch.testing.assert_close(state.objective.detach(), ref.objective.detach(), rtol=0, atol=EXACT)
    torch.testing.assert_close(
        state.constraints.detach(), ref.constraints.detach(), rtol=0, atol=EXACT
    )
    w = torch.linspace(0.5, 1.5, ref.constraints.numel(), dtype=F64)
    got = vjp(0.7, w)
    want = torch.autograd.grad(0.7 * ref.objective + (w * ref.constraints).sum(), v)
    torch.testing.assert_close(
        got, torch.cat([t.reshape(-1) for t in want]), rtol=0, atol=EXACT
    )
    for p, q in zip(state.preferences, ref.preferences, strict=True):
        torch.testing.assert_close(p.mean().detach(), q.mean().detach(), rtol=0, atol=EXACT)
        torch.testing.assert_close(
            p.covariance().detach(), q.covariance().detach(), rtol=0, atol=EXACT
        )
        torch.testing.assert_close(p.cholesky.detach(), q.cholesky.detach(), rtol=0, atol=EXACT)
    # the path asked for is the one that ran
    assert (problem.evaluator._fused2 is not None) == fused


def test_step_blocks_gather_each_steps_variables():
    from ergodic_dso.solvers.al import _step_blocks

    problem = make_problem(2, **CASES["mean+cov"])
    shapes = problem.variable_shapes()
    idx = _step_blocks(problem, shapes)
    T = problem.T
    assert idx.shape == (T, 2 * (2 + 4))
    x = torch.cat([v.detach().reshape(-1) for v in problem.variables()])
    parts = [v.detach() for v in problem.variables()]
    for t in (0, 3, T - 1):
        want = torch.cat([p[t].reshape(-1) for p in parts])
        torch.testing.assert_close(x[idx[t]], want)
    # not separable: smoothness couples steps, the aggregated constraint sums over them
    assert _step_blocks(make_problem(2, **CASES["mixed-smooth"]), shapes) is None
    agg = make_problem(2, **CASES["aggregate"])
    assert _step_blocks(agg, agg.variable_shapes()) is None


def test_block_bfgs_minimises_a_separable_quadratic_fast():
    """Per-step BFGS on ``sum_t (x_t - c_t)^T A_t (x_t - c_t) / 2``, blocks of condition 1e3
    whose scales differ by 10 across steps: the block model reaches the minimiser in about
    40 iterations, L-BFGS with the same line search not within 1000 (measured)."""
    from ergodic_dso.solvers.al import _BlockBFGS, _lbfgs, _LBFGSMemory

    g = torch.Generator().manual_seed(0)
    T, B = 20, 6
    Q = torch.linalg.qr(torch.randn(T, B, B, generator=g, dtype=F64))[0]
    eig = torch.logspace(0, 3, B, dtype=F64) * torch.logspace(0, 1, T, dtype=F64)[:, None]
    A = Q @ torch.diag_embed(eig) @ Q.mT
    c = torch.randn(T, B, generator=g, dtype=F64)

    def fg(z):
        r = z.view(T, B) - c
        Ar = (A @ r.unsqueeze(-1)).squeeze(-1)
        return float(0.5 * (r * Ar).sum()), Ar.reshape(-1), None

    x0 = torch.zeros(T * B, dtype=F64)
    index = torch.arange(T * B).view(T, B)
    f, gr, _ = fg(x0)
    block = _lbfgs(fg, x0, f, gr, None, _BlockBFGS(index), 1000, 1e-9, 1e-14)
    full = _lbfgs(fg, x0, f, gr, None, _LBFGSMemory(20), 1000, 1e-9, 1e-14)
    assert 10 * block.iterations < full.iterations
    torch.testing.assert_close(block.x.view(T, B), c, rtol=0, atol=1e-8)
    assert block.iterations < 60


def _head_on(T: int = 12) -> eds.CouplingProblem:
    """Two agents walking at each other, 0.4 m apart laterally (each side clear), a wall box
    beside one of them."""
    priors = [
        eds.GaussianPreference.straight_line(
            torch.tensor(start, dtype=F64), torch.tensor(goal, dtype=F64),
            speed, 0.25, T, std=0.3, diffusion=0.02,
        )
        for start, goal, speed in (([-2.0, 0.2], [2.0, 0.2], 1.0), ([2.0, -0.2], [-2.0, -0.2], 1.2))
    ]
    walls = torch.tensor([[[-0.5, 1.0], [0.5, 2.0]]], dtype=F64)
    bound = 0.3 * float(eds.overlap(priors[0], priors[1]).max())
    return eds.CouplingProblem(priors, max_overlap=bound, walls=walls)


def test_block_and_lbfgs_models_reach_the_same_plan(monkeypatch):
    import ergodic_dso.solvers.al as solver

    problem = _head_on()
    opts = {"tol": 1e-6, "ftol": 1e-12, "max_outer": 30, "max_inner": 200}
    block = eds.solve(problem, **opts)
    monkeypatch.setattr(solver, "BLOCK_QUASI_NEWTON", False)
    lbfgs = eds.solve(problem, **opts)
    assert block.converged and lbfgs.converged
    assert abs(block.objective - lbfgs.objective) <= 1e-6 * abs(lbfgs.objective)
    for p, q in zip(block.preferences, lbfgs.preferences, strict=True):
        torch.testing.assert_close(p.mean(), q.mean(), rtol=0, atol=1e-4)
        torch.testing.assert_close(p.covariance(), q.covariance(), rtol=0, atol=1e-4)
    assert block.evaluations < lbfgs.evaluations


@pytest.mark.parametrize("path", EVALUATION_PATHS)
@pytest.mark.parametrize("case", ["points-pairs", "mean+cov"])
def test_evaluate_vjp_float32(case, path, use_path):
    """The written-out path in float32 against float64 (same tolerances as the stacked
    evaluation's)."""
    p64 = make_problem(2, **CASES[case])
    p32 = make_problem(2, dtype=torch.float32, **CASES[case])
    use_path(p64, path)
    fused = use_path(p32, path)
    x64 = torch.cat([t.detach().reshape(-1) for t in _perturbed(p64, 6)])
    s64, vjp64 = p64.evaluate_vjp(x64)
    s32, vjp32 = p32.evaluate_vjp(x64.float())
    assert s32.constraints.dtype == torch.float32
    obj = float(s64.objective)
    assert abs(float(s32.objective) - obj) <= F32_OBJ_RTOL * max(abs(obj), 1.0)
    torch.testing.assert_close(s32.constraints.double(), s64.constraints, rtol=0, atol=F32_G_ATOL)
    w = torch.linspace(0.5, 1.5, s64.constraints.numel(), dtype=F64)
    g64, g32 = vjp64(1.0, w), vjp32(1.0, w.float())
    assert g32.dtype == torch.float32
    assert (p32.evaluator._fused2 is not None) == fused
    scale = float(g64.abs().max())
    assert float((g32.double() - g64).abs().max()) <= F32_GRAD_RTOL * max(scale, 1.0)


def test_fused_walls_leave_out_only_negligible_terms():
    """The fused evaluation's wall rows leave out terms bounded by ``exp(-NEGLIGIBLE)``
    (``measures/_bvn2_numba.py``, "Negligible terms"): on the bottleneck's walls (long
    walls, most of them far from the agents), with a moving spread, a constant one and the
    sub-steps, the constraints and the gradient move by less than that bound allows against
    the same evaluation keeping every term, and the objective not at all."""
    pytest.importorskip("numba")
    from ergodic_dso.measures._boxes import NEGLIGIBLE
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.problem.motion import Motion

    T = 12
    g = torch.Generator().manual_seed(5)
    walls = bottleneck().walls.to(F64)
    line = torch.linspace(0.0, 1.0, T, dtype=F64)[:, None]
    priors = []
    for a, (x0, x1) in enumerate([(-5.0, 4.0), (4.5, -5.0), (-1.5, 1.5)]):
        m = torch.cat([x0 + (x1 - x0) * line, 0.3 * a - 0.3 + 0.1 * torch.randn(T, 1, generator=g,
                                                                           dtype=F64)], 1)
        C = torch.tensor([[0.09, 0.02 * a], [0.02 * a, 0.06]], dtype=F64).expand(T, 2, 2)
        priors.append(eds.GaussianPreference(m, C))
    start = torch.stack([p.mean()[0] for p in priors]) - 0.05
    motion = Motion(start, torch.full((3,), 2.0, dtype=F64), 1)
    problem = eds.CouplingProblem(
        priors, optimize=["mean+cov", "mean", "mean+cov"], max_overlap=0.05, walls=walls,
        max_wall_mass=0.01, collision_width=0.2, trajectory_wall_std=0.2, motion=motion,
    )
    fast = problem.evaluator.array_path()
    assert fast is not None and fast.neglect == NEGLIGIBLE
    x0 = torch.cat([v.detach().reshape(-1) for v in problem.variables()]).numpy()
    rng = np.random.default_rng(3)
    cells = walls.shape[0]
    for _ in range(5):
        x = x0 + 0.05 * rng.standard_normal(x0.size)
        fast.neglect = NEGLIGIBLE
        e = fast.evaluate_array(x)
        fast.neglect = math.inf
        full = fast.evaluate_array(x)
        assert e.objective == full.objective
        w = rng.uniform(0.5, 1.5, e.constraints.size)
        grad, grad_full = e.backward(0.7, w), full.backward(0.7, w)
        dg = np.abs(e.constraints - full.constraints).max()
        # a mass by at most exp(-Q) per cell, over max_wall
        assert dg <= cells * math.exp(-NEGLIGIBLE) / 0.01
        # a partial by at most 10 exp(-Q) per cell over the deviation (>= 0.1 here; the
        # sub-step of the first interval halves it), times the rows' weights
        bound = w.sum() * 10 * cells * math.exp(-NEGLIGIBLE) / (0.01 * 0.05)
        assert np.abs(grad - grad_full).max() <= bound
        # the setting reaches the kernels: leaving out terms up to exp(-2) moves the rows
        fast.neglect = 2.0
        assert np.abs(fast.evaluate_array(x).constraints - full.constraints).max() > 1e-6
        fast.neglect = NEGLIGIBLE
