"""The aggregated constraint in log form, and overlaps of tiny bounds, evaluated exactly.

* The aggregated constraint ``log(sum_k <P_i^t, P_j^t> / b + sum P_i^t(W) / p_wall) - log T``
  equals the same log-sum computed here from the public measures
  (:func:`~ergodic_dso.measures.overlaps.log_overlap`,
  :func:`~ergodic_dso.measures.walls.wall_mass`) with ``torch.logsumexp``, to ``1e-10``,
  at bounds from ``0.05`` down to ``1e-300`` (where the plain sum of ratios overflows);
* the stacked Gaussian evaluator's written-out vector-Jacobian product equals autograd
  through the reference evaluator to ``1e-10`` (relative to the gradient's size), and both
  pass ``torch.autograd.gradcheck`` in float64 (the written-out one wrapped in an
  ``autograd.Function``);
* in float32 the constraint stays finite at ``1e-300`` and within float32 round-off of the
  float64 value;
* :func:`~ergodic_dso.problem._aggregate.log_total` where everything underflows (finite,
  zero gradient), with an infinite ratio (``+inf``, not NaN), and its written-out gradient
  against autograd;
* particle pairs whose bound lies below what the kernel-table product can represent are
  evaluated in log space: the exact log-overlap of two sets ``e^-2500`` apart, where the
  product would stop at the dtype's smallest number.
"""

from __future__ import annotations

import math

import pytest
import torch

import ergodic_dso as eds
from ergodic_dso.measures.overlaps import log_overlap
from ergodic_dso.measures.walls import wall_mass
from ergodic_dso.problem._aggregate import log_total, log_total_vjp

F64 = torch.float64
EXACT = 1e-10
BOUNDS = [0.05, 1e-30, 1e-100, 1e-300]


def _problem(bound: float, walls: bool, dtype=F64, T: int = 6) -> eds.CouplingProblem:
    """Two Gaussians head-on, 0.3 m apart laterally (they meet near the last step), and a
    wall block beside their path."""
    robot = eds.GaussianPreference.straight_line(
        torch.tensor([-1.1, -0.15]), torch.tensor([5.0, -0.15]), 1.0, 0.2, T, std=0.3,
        diffusion=0.02, dtype=dtype)
    human = eds.GaussianPreference.straight_line(
        torch.tensor([1.1, 0.15]), torch.tensor([-5.0, 0.15]), 1.2, 0.2, T, std=0.3,
        diffusion=0.02, dtype=dtype)
    boxes = torch.tensor([[[-0.4, 0.5], [0.4, 1.5]]], dtype=dtype) if walls else None
    return eds.CouplingProblem(
        [robot, human], max_overlap=bound, walls=boxes, aggregate=True, collision_width=0.15
    )


def _perturbed(problem: eds.CouplingProblem, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for v in problem.variables():
        noise = 0.1 * torch.randn(v.shape, generator=g, dtype=F64).to(v.dtype)
        out.append((v.detach() + noise).requires_grad_(True))
    return out


def _independent(problem: eds.CouplingProblem, variables, bound: float) -> float:
    """The aggregated constraint from the public measures, in float64 and log space."""
    prefs = [p.detach().to(dtype=F64) for p in problem.preferences(variables)]
    terms = [
        log_overlap(prefs[i], prefs[j], problem.collision_width) - math.log(bound)
        for i, j in problem.pairs
    ]
    if problem.walls is not None:
        walls = problem.walls.to(dtype=F64)
        terms += [torch.log(wall_mass(p, walls) / problem.max_wall_mass) for p in prefs]
    return float(torch.logsumexp(torch.cat(terms), 0)) - math.log(problem.T)


@pytest.mark.parametrize("walls", [False, True], ids=["pairs", "walls"])
@pytest.mark.parametrize("bound", BOUNDS)
def test_value_is_the_log_sum_of_the_ratios(bound, walls):
    problem = _problem(bound, walls)
    assert problem.gaussian_stacked
    v = _perturbed(problem)
    want = _independent(problem, v, bound)
    assert math.isfinite(want)
    ref = problem.evaluate_loop(v).constraints
    fast = problem.evaluate(v).constraints
    x = torch.cat([t.detach().reshape(-1) for t in v])
    written, _ = problem.evaluate_vjp(x)
    for g in (ref, fast, written.constraints):
        assert g.shape == (1,)
        assert abs(float(g.detach()) - want) <= EXACT * max(1.0, abs(want)), float(g.detach())
    # its relative violation is the one of the sum: exp(g) - 1
    rel = problem.relative_violation(ref.detach())
    assert float(rel) == pytest.approx(max(math.expm1(want), 0.0), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("numpy", [True, False], ids=["numpy", "torch"])
@pytest.mark.parametrize("walls", [False, True], ids=["pairs", "walls"])
@pytest.mark.parametrize("bound", BOUNDS)
def test_written_out_gradient_equals_autograd(bound, walls, numpy):
    problem = _problem(bound, walls)
    problem.evaluator.numpy_on_cpu = numpy
    v = _perturbed(problem, 1)
    x = torch.cat([t.detach().reshape(-1) for t in v])
    _, vjp = problem.evaluate_vjp(x)
    ref = problem.evaluate_loop(v)
    for w_obj, w_c in [(0.7, 1.3), (0.0, 2.0), (1.0, 0.0)]:
        w = torch.tensor([w_c], dtype=F64)
        got = vjp(w_obj, w)
        want = torch.cat([
            t.reshape(-1)
            for t in torch.autograd.grad(
                w_obj * ref.objective + (w * ref.constraints).sum(), v, retain_graph=True
            )
        ])
        assert bool(torch.isfinite(got).all())
        scale = max(float(want.abs().max()), 1.0)
        assert float((got - want).abs().max()) <= EXACT * scale


class _WrittenOut(torch.autograd.Function):
    """``x -> (objective, aggregated constraint)`` by :meth:`CouplingProblem.evaluate_vjp`,
    its backward the written-out vector-Jacobian product (for gradcheck)."""

    @staticmethod
    def forward(ctx, x, problem):
        ctx.problem = problem
        ctx.save_for_backward(x)
        state, _ = problem.evaluate_vjp(x)
        return torch.cat([state.objective.detach().reshape(1), state.constraints.detach()])

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        _, vjp = ctx.problem.evaluate_vjp(x)  # one vector-Jacobian product per evaluation
        return vjp(float(grad[0]), grad[1:]), None


@pytest.mark.parametrize("walls", [False, True], ids=["pairs", "walls"])
@pytest.mark.parametrize("bound", [1e-30, 1e-300])
def test_gradcheck(bound, walls):
    problem = _problem(bound, walls, T=3)
    v = _perturbed(problem, 2)
    shapes = [t.shape for t in v]
    sizes = [t.numel() for t in v]
    x = torch.cat([t.detach().reshape(-1) for t in v]).requires_grad_(True)

    def reference(flat):
        parts = [p.view(s) for p, s in zip(flat.split(sizes), shapes, strict=True)]
        state = problem.evaluate_loop(parts)
        return torch.cat([state.objective.reshape(1), state.constraints])

    assert torch.autograd.gradcheck(reference, (x,), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(lambda t: _WrittenOut.apply(t, problem), (x,), eps=1e-6,
                                    atol=1e-6)


def test_particle_problem_gradcheck_at_1e300():
    """Weights-only particles at a bound of 1e-300, evaluated in log space (the kernel-table
    product cannot represent such overlaps), by gradcheck through the reference evaluator."""
    g = torch.Generator().manual_seed(4)
    a = eds.ParticlePreference(torch.randn(2, 5, 2, generator=g, dtype=F64), bandwidth=0.3)
    b = eds.ParticlePreference(torch.randn(2, 5, 2, generator=g, dtype=F64) + 1.0, bandwidth=0.3)
    for aggregate in (True, False):
        problem = eds.CouplingProblem([a, b], max_overlap=1e-300, aggregate=aggregate)
        v = _perturbed(problem, 5)
        x = torch.cat([t.detach().reshape(-1) for t in v]).requires_grad_(True)
        shapes = [t.shape for t in v]

        def f(flat, problem=problem, shapes=shapes):
            parts = [p.view(s) for p, s in zip(flat.split([s.numel() for s in shapes]),
                                                shapes, strict=True)]
            state = problem.evaluate_loop(parts)
            return torch.cat([state.objective.reshape(1), state.constraints])

        assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-6)


def test_float32_stays_finite_at_1e300():
    p64, p32 = _problem(1e-300, True), _problem(1e-300, True, dtype=torch.float32)
    v64 = _perturbed(p64, 3)
    v32 = [t.detach().float().requires_grad_(True) for t in v64]
    g64 = float(p64.evaluate_loop(v64).constraints.detach())
    for g32 in (p32.evaluate(v32).constraints.detach(),
                p32.evaluate_loop(v32).constraints.detach()):
        assert g32.dtype == torch.float32 and bool(torch.isfinite(g32).all())
        # float32 round-off of log-overlaps near log(1e-300) = -690.8 (ulp 6e-5)
        assert abs(float(g32) - g64) <= 1e-6 * 690.8 + 1e-4, (float(g32), g64)
    x = torch.cat([t.detach().reshape(-1) for t in v32])
    _, vjp = p32.evaluate_vjp(x)
    assert bool(torch.isfinite(vjp(1.0, torch.ones(1))).all())


# -- the log-sum itself ---------------------------------------------------------------------
def test_log_total_matches_logsumexp_and_its_gradient():
    g = torch.Generator().manual_seed(6)
    log_r = (300.0 * torch.randn(12, generator=g, dtype=F64)).requires_grad_(True)
    u = torch.rand(5, generator=g, dtype=F64).requires_grad_(True)
    value, _, _ = log_total(log_r, u)
    want = torch.logsumexp(torch.cat([log_r, u.log()]), 0)
    assert abs(float((value - want).detach())) <= EXACT * max(1.0, abs(float(want.detach())))
    g_r, g_u = torch.autograd.grad(value, (log_r, u))
    h_r, h_u = log_total_vjp(torch.tensor(1.0, dtype=F64), log_r.detach(), u.detach())
    torch.testing.assert_close(h_r, g_r, rtol=1e-12, atol=1e-300)
    torch.testing.assert_close(h_u, g_u, rtol=1e-12, atol=1e-300)
    # the weights of a log-sum-exp
    assert float(g_r.sum() + (g_u * u.detach()).sum()) == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_log_total_when_everything_underflows(dtype):
    log_r = torch.full((4,), -math.inf, dtype=dtype, requires_grad=True)
    u = torch.zeros(3, dtype=dtype, requires_grad=True)
    value, _, _ = log_total(log_r, u)
    v = float(value.detach())
    assert math.isfinite(v) and v < -80.0  # met by tens of nats
    g_r, g_u = torch.autograd.grad(value, (log_r, u))
    assert bool((g_r == 0).all() and (g_u == 0).all())
    h_r, h_u = log_total_vjp(torch.tensor(5.0, dtype=dtype), log_r.detach(), u.detach())
    assert bool((h_r == 0).all() and (h_u == 0).all())


def test_log_total_with_an_infinite_ratio_is_infinite():
    value, _, _ = log_total(torch.tensor([0.0, math.inf], dtype=F64), None)
    assert float(value.detach()) == math.inf
    value, _, _ = log_total(None, torch.tensor([0.5, 0.25], dtype=F64))
    assert float(value) == pytest.approx(math.log(0.75), rel=1e-15)


# -- particle overlaps below the table's range ------------------------------------------------
def test_particle_overlap_below_the_table_range_is_exact():
    """Agent 0 carries its weight at ``x = 10``, agent 1 at ``x = 20`` (kernel ``e^-2500``);
    their other particles sit 0.05 apart, which sets the table's scale. The product ``w^T K
    w`` would floor at the dtype's smallest number; a bound that low is evaluated in log
    space and gives the exact log-overlap."""
    h = 0.1
    xa = torch.tensor([[[0.0, 0.0], [10.0, 0.0]]], dtype=F64)
    xb = torch.tensor([[[0.05, 0.0], [20.0, 0.0]]], dtype=F64)
    lw = torch.tensor([[-math.inf, 0.0]], dtype=F64)
    a = eds.ParticlePreference(xa, lw, bandwidth=h)
    b = eds.ParticlePreference(xb, lw, bandwidth=h)
    # N(10; 0, 2 h^2) in 2-D: -log(2 pi 2 h^2) - 100 / (4 h^2)
    exact = -math.log(4 * math.pi * h * h) - 100.0 / (4 * h * h)
    assert exact < -2400
    torch.testing.assert_close(log_overlap(a, b), torch.tensor([exact], dtype=F64))
    tiny = eds.CouplingProblem([a, b], max_overlap=1e-300, optimize=["weights", "fixed"])
    got = tiny.pair_log_overlaps([a, b])
    assert abs(float(got) - exact) <= EXACT * abs(exact)
    # a moderate bound keeps the product (and its floor, far below that bound)
    moderate = eds.CouplingProblem([a, b], max_overlap=0.05, optimize=["weights", "fixed"])
    floored = float(moderate.pair_log_overlaps([a, b]))
    assert exact < floored < math.log(0.05) - 600
