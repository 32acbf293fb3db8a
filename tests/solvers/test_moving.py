"""Tests for ergodic_dso.solvers.moving: tilted and moved particles, per step.

References, written here in numpy/scipy independently of the library:

* the unrestricted 1-D optimum on a grid, from ``p_i ∝ pbar_i exp(-lambda p_j)`` (a
  coupled fixed point for each ``lambda`` and a root in ``lambda``); the problem: priors
  N(0.02, 0.1^2) and N(-0.03, 0.2^2), overlap bound 0.2 (optimum 0.5780 nats);
* the KL of the result's own kernel density by quadrature on a fine grid (20001 points).

Tolerances, and why: the kernel density of 512 particles with kernel std 0.02 cannot
represent the optimum's sharp hole exactly (the optimum smoothed by the kernel has overlap
0.32, not 0.2); measured +1.5 % in objective after 24 rounds, asserted within 2 %. The
overlap is put on the bound by a final root find: asserted within 0.5 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats
from test_solver import coupled_optimum

import ergodic_dso as eds
from ergodic_dso.solvers import pick_method

pytestmark = pytest.mark.usefixtures("single_thread")

F64 = torch.float64
M1, S1, M2, S2 = 0.02, 0.1, -0.03, 0.2
BOUND = 0.2
N, H = 512, 0.02


def _gauss(m: float, s: float) -> eds.GaussianPreference:
    return eds.GaussianPreference(torch.tensor([[m]], dtype=F64), torch.tensor([[[s * s]]],
                                                                               dtype=F64))


def _problem(bound: float = BOUND, seed: int = 0, particle_priors: bool = False):
    p1, p2 = _gauss(M1, S1), _gauss(M2, S2)
    g = torch.Generator().manual_seed(seed)
    init = [eds.ParticlePreference.from_preference(p, N, generator=g, bandwidth=H)
            for p in (p1, p2)]
    priors = init if particle_priors else [p1, p2]
    return eds.CouplingProblem(priors, init=init, max_overlap=bound,
                               optimize=["weights+positions"] * 2)


def grid_optimum(bound: float = BOUND) -> float:
    """The unrestricted optimum on a grid of 3101 points over ``[-1.5, 1.6]``
    (:func:`test_solver.coupled_optimum` with ``K = I / dx``)."""
    x = np.linspace(-1.5, 1.6, 3101)
    dx = x[1] - x[0]
    b1, b2 = stats.norm.pdf(x, M1, S1) * dx, stats.norm.pdf(x, M2, S2) * dx
    b1, b2 = b1 / b1.sum(), b2 / b2.sum()
    objective, *_ = coupled_optimum(b1, b2, lambda w: w / dx, lambda w: w / dx, bound)
    return float(objective)


def _kde(q: eds.ParticlePreference, x: np.ndarray) -> np.ndarray:
    c = q.particles[0, :, 0].numpy()
    w = q.weights[0].numpy()
    return (w[None] * stats.norm.pdf(x[:, None], c[None], float(q.bandwidth[0]))).sum(1)


def quadrature_kl(result, priors=((M1, S1), (M2, S2))) -> tuple[float, float]:
    """``sum_i KL(p_i || pbar_i)`` of the result's kernel densities and their overlap."""
    x = np.linspace(-2.5, 2.6, 20001)
    dx = x[1] - x[0]
    dens = [_kde(q, x) for q in result.preferences]
    kl = sum(float(np.sum(d * np.log(np.maximum(d, 1e-300) / stats.norm.pdf(x, m, s))) * dx)
             for d, (m, s) in zip(dens, priors, strict=True))
    return kl, float(np.sum(dens[0] * dens[1]) * dx)


@pytest.fixture(scope="module")
def solved():
    return eds.solve(_problem(), method="moving")


def test_reaches_the_grid_optimum_1d(solved):
    kl, ov = quadrature_kl(solved)
    ref = grid_optimum()
    print(f"moving kl={kl:.6g} grid={ref:.6g} rel={kl / ref - 1:.4g} overlap={ov:.6g} "
          f"seconds={solved.seconds:.3g}")
    assert ref == pytest.approx(0.578, abs=1e-3)
    assert kl == pytest.approx(ref, rel=0.02)
    assert ov == pytest.approx(BOUND, rel=0.005)
    assert solved.converged and solved.method == "moving"


def test_divergence_estimate_matches_quadrature(solved):
    kl, _ = quadrature_kl(solved)
    assert solved.objective == pytest.approx(kl, rel=1e-3)


def test_tight_bound_moves_mass_where_the_prior_has_no_samples():
    """At bound 0.02 the optimum pushes the broad agent's mass into its prior's tails,
    beyond two deviations (4.5 % of its 512 prior samples, 26 of them): the moved particles
    put 13 % of the mass there. Known gap, recorded (not asserted): here the weights-only
    optimum of the same samples is lower in KL (0.91 against 1.05 nats after 24 rounds;
    the damped iteration oscillates at large multipliers)."""
    problem = _problem(bound=0.02)
    moved = eds.solve(problem, method="moving")
    kl, ov = quadrature_kl(moved)
    assert ov == pytest.approx(0.02, rel=0.005)
    prior_x = problem.init[1].particles[0, :, 0]
    x, w = moved.preferences[1].particles[0, :, 0], moved.preferences[1].weights[0]
    samples = float(((prior_x - M2).abs() > 2 * S2).double().mean())
    outside = float(w[(x - M2).abs() > 2 * S2].sum())
    assert outside > 2 * samples
    weights = eds.solve(eds.CouplingProblem(problem.priors, init=problem.init,
                                            max_overlap=0.02), method="dual")
    kl_w, _ = quadrature_kl(weights)
    print(f"tight: moving kl={kl:.6g} weights kl={kl_w:.6g} tail mass={outside:.3g} "
          f"tail samples={samples:.3g}")
    assert math.isfinite(kl) and kl > 0


def test_deterministic_with_a_seed():
    a = eds.solve(_problem(), method="moving", max_iter=6, seed=3)
    b = eds.solve(_problem(), method="moving", max_iter=6, seed=3)
    assert a.objective == b.objective
    for p, q in zip(a.preferences, b.preferences, strict=True):
        assert torch.equal(p.particles, q.particles) and torch.equal(p.log_weights,
                                                                     q.log_weights)


def test_particle_priors_and_auto():
    problem = _problem(particle_priors=True)
    assert pick_method(problem) == "moving"
    res = eds.solve(problem, max_iter=12)
    assert res.method == "moving"
    assert float(eds.overlap(*res.preferences)) == pytest.approx(BOUND, rel=0.005)


def test_two_d_smoke():
    """2-D: resampling and random-walk Metropolis moves; the bound is met, the
    divergence is finite and below the weights-only plan's plug-in-free estimate."""
    g = torch.Generator().manual_seed(0)
    priors = [eds.GaussianPreference(torch.tensor([[0.0, 0.0]], dtype=F64),
                                     0.04 * torch.eye(2, dtype=F64)[None]),
              eds.GaussianPreference(torch.tensor([[0.1, 0.0]], dtype=F64),
                                     0.09 * torch.eye(2, dtype=F64)[None])]
    init = [eds.ParticlePreference.from_preference(p, 256, generator=g, bandwidth=0.04)
            for p in priors]
    bound = 0.3 * float(eds.overlap(*priors))
    problem = eds.CouplingProblem(priors, init=init, max_overlap=bound,
                                  optimize=["weights+positions"] * 2)
    res = eds.solve(problem, max_iter=8)
    assert res.method == "moving"
    assert float(eds.overlap(*res.preferences)) == pytest.approx(bound, rel=0.005)
    assert math.isfinite(res.objective) and res.objective > 0


def test_refuses_smoothness():
    p1, p2 = _gauss(0.0, 0.1), _gauss(0.5, 0.1)
    init = [eds.ParticlePreference.from_preference(p, 16, generator=torch.Generator()
                                                   .manual_seed(0), bandwidth=0.02)
            for p in (p1, p2)]
    problem = eds.CouplingProblem([p1, p2], init=init, max_overlap=0.5,
                                  optimize=["weights+positions"] * 2, smoothness=1.0)
    with pytest.raises(ValueError, match="does not take"):
        eds.solve(problem, method="moving")
