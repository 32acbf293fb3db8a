"""Tests for ergodic_dso.solvers.moving: particles whose positions and weights are solved for.

References, written here in numpy/scipy independently of the library:

* the unrestricted 1-D two-agent optimum on a grid (3101 points over ``[-1.5, 1.6]``),
  from ``p_i ∝ pbar_i exp(-lambda p_j)``: the problem is not convex and has several
  stationary points, so the reference is the lowest of :func:`test_solver.coupled_optimum`
  (whose fixed point is warm-started from one ``lambda`` to the next) and of the same fixed
  point restarted at every ``lambda`` from the prior and from the best split of the line
  into one agent's interval and the other's complement (:func:`best_optimum`). Priors
  N(0.02, 0.1^2) and N(-0.03, 0.2^2); at bound 0.2 the optimum is 0.5775 nats (the warm
  start's 0.5780), at 0.02 it is 0.7847 (the warm start's stationary point: 1.1213);
* the best *kernel density* of the particles' width on the same problem
  (:func:`kernel_optimum`): mirror descent on point masses on a grid whose kernel density
  is the plan, started from the same split, the multiplier by a root on the exact overlap;
* the one-agent problem against a fixed Gaussian obstacle, convex, exact on a grid
  (:func:`test_solver.block_optimum`);
* the KL of a result's own kernel densities by quadrature on a fine grid (1-D: 20001
  points; 2-D: 401 x 401), and their overlap by the same quadrature.

Tolerances, and why:

* bound 0.2, 512 samples, kernel std 0.02: within 2 % of the grid optimum (measured +0.56 %;
  the kernel density's own floor is +0.37 %), overlap within 0.5 % of the bound;
* the obstacle (bound 1 % of the prior's overlap: the optimum puts 99.7 % of its mass
  beyond two prior deviations, where 25 of the 512 samples lie): within 2 % of the exact
  optimum (measured +0.04 %), overlap within 0.5 %;
* two agents at bound 0.02: no kernel density of std 0.02 comes within 2 % of the
  unrestricted optimum (the kernel-restricted reference is +5.0 % above it: the optimum's
  two agents meet at an edge sharper than the kernel), so the solver is held to 1 % of
  that reference (measured +0.2 %) and below the weights-only optimum of the same samples;
* the reported objective against quadrature: 1e-3 relative;
* 2-D ("door A or door B", 48 samples per agent, three steps): every step's overlap at most
  2e-3 above its bound on the grid (the door step on it), the moved particles' KL below the
  reweighted samples' at every step (measured 0.551 against 1.523 nats in all).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import optimize, stats
from test_solver import block_optimum, coupled_optimum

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


# -- references ------------------------------------------------------------------------------

GRID = np.linspace(-1.5, 1.6, 3101)


def _grid_priors(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dx = x[1] - x[0]
    b1, b2 = stats.norm.pdf(x, M1, S1) * dx, stats.norm.pdf(x, M2, S2) * dx
    return b1 / b1.sum(), b2 / b2.sum()


def best_split() -> tuple[float, float]:
    """The interval ``[a, c]`` for agent 1, the rest of the line for agent 2, that maximises
    ``P1([a, c]) P2(outside)`` (no overlap at all): ``(a, c)``, on a 0.0025 lattice."""
    a = np.linspace(-1.0, 1.0, 801)
    lo, hi = np.meshgrid(a, a, indexing="ij")
    p1 = stats.norm.cdf(hi, M1, S1) - stats.norm.cdf(lo, M1, S1)
    p2 = 1 - (stats.norm.cdf(hi, M2, S2) - stats.norm.cdf(lo, M2, S2))
    with np.errstate(divide="ignore", invalid="ignore"):
        score = np.where(hi > lo, np.log(p1) + np.log(p2), -np.inf)
    k = np.unravel_index(np.argmax(score), score.shape)
    return float(lo[k]), float(hi[k])


def _restarted_optimum(b1, b2, dx, bound, w2_start) -> float:
    """The coupled fixed point ``w1 ∝ b1 exp(-lam w2 / dx)``, ``w2 ∝ b2 exp(-lam w1 / dx)``
    restarted from ``w2_start`` at every ``lam``, ``lam`` by a root; its objective."""
    lb1, lb2 = np.log(b1), np.log(b2)

    def fixed_point(lam):
        w2 = w2_start
        for _ in range(20000):
            a = lb1 - lam * w2 / dx
            w1 = np.exp(a - a.max())
            w1 /= w1.sum()
            a = lb2 - lam * w1 / dx
            new = np.exp(a - a.max())
            new /= new.sum()
            done = np.abs(new - w2).max() <= 1e-13 * new.max()
            w2 = new
            if done:
                break
        return w1, w2

    lam = optimize.brentq(lambda v: math.log(np.prod(fixed_point(v), 0).sum() / dx / bound),
                          1e-3, 50.0, xtol=1e-9)
    w1, w2 = fixed_point(lam)
    return float(np.sum(w1 * np.log(w1 / b1)) + np.sum(w2 * np.log(w2 / b2)))


def best_optimum(bound: float) -> float:
    """The unrestricted optimum on :data:`GRID`: the lowest of the warm-started fixed point
    (:func:`test_solver.coupled_optimum`) and of fixed points restarted from the prior and
    from :func:`best_split`."""
    x, dx = GRID, GRID[1] - GRID[0]
    b1, b2 = _grid_priors(x)
    warm, *_ = coupled_optimum(b1, b2, lambda w: w / dx, lambda w: w / dx, bound)
    a, c = best_split()
    split = np.where((x > a) & (x < c), 1e-9 * b2, b2)
    return min(float(warm), *(_restarted_optimum(b1, b2, dx, bound, s / s.sum())
                              for s in (b2, split)))


def kernel_optimum(bound: float, h: float, rounds: int = 400) -> float:
    """``min sum_i KL(G_h pi_i || pbar_i)`` s.t. ``<G_h pi_1, G_h pi_2> <= bound`` over point
    masses ``pi_i`` on a grid of spacing ``h / 4``: ``rounds`` of mirror descent
    ``pi_i <- pi_i exp(-G_h log(p_i / pbar_i) - lam G_h p_j)`` from :func:`best_split`, each
    with the ``lam`` whose step puts the exact overlap on the bound. Returns the grid KL."""
    x = np.arange(-1.6, 1.6 + 1e-12, h / 4)
    dx = x[1] - x[0]
    G = stats.norm.pdf(x[:, None] - x[None], 0, h) * dx
    lp = [stats.norm.logpdf(x, M1, S1), stats.norm.logpdf(x, M2, S2)]
    a, c = best_split()
    inside = (x > a) & (x < c)
    pi = [np.where(inside, np.exp(lp[0]), 1e-20), np.where(inside, 1e-20, np.exp(lp[1]))]
    pi = [v / v.sum() for v in pi]

    def densities(masses):
        return [G @ m / dx for m in masses]

    for _ in range(rounds):
        p = densities(pi)
        base = [np.log(pi[i]) - G @ (np.log(p[i]) - lp[i]) for i in range(2)]
        field = [G @ p[1 - i] for i in range(2)]

        def step(lam, base=base, field=field):
            out = []
            for i in range(2):
                v = base[i] - lam * field[i]
                v = np.exp(v - v.max())
                out.append(np.maximum(v / v.sum(), 1e-300))
            return out

        def gap(lam):
            q = densities(step(lam))
            return math.log(np.sum(q[0] * q[1]) * dx / bound)

        lam = 0.0 if gap(0.0) <= 0 else optimize.brentq(gap, 0.0, 1e3, xtol=1e-10)
        pi = step(lam)
    p = densities(pi)
    return float(sum(np.sum(p[i] * (np.log(p[i]) - lp[i])) * dx for i in range(2)))


def _kde(q: eds.ParticlePreference, x: np.ndarray, t: int = 0) -> np.ndarray:
    c = q.particles[t, :, 0].numpy()
    w = q.weights[t].numpy()
    return (w[None] * stats.norm.pdf(x[:, None], c[None], float(q.bandwidth[t]))).sum(1)


def quadrature_kl(result, priors=((M1, S1), (M2, S2))) -> tuple[float, float]:
    """``sum_i KL(p_i || pbar_i)`` of the result's kernel densities and their overlap."""
    x = np.linspace(-2.5, 2.6, 20001)
    dx = x[1] - x[0]
    dens = [_kde(q, x) for q in result.preferences]
    kl = sum(float(np.sum(d * np.log(np.maximum(d, 1e-300) / stats.norm.pdf(x, m, s))) * dx)
             for d, (m, s) in zip(dens, priors, strict=True))
    return kl, float(np.sum(dens[0] * dens[1]) * dx)


# -- 1-D -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def solved():
    return eds.solve(_problem(), method="moving")


def test_reaches_the_grid_optimum_1d(solved):
    kl, ov = quadrature_kl(solved)
    ref = best_optimum(BOUND)
    print(f"moving kl={kl:.6g} grid={ref:.6g} rel={kl / ref - 1:.4g} overlap={ov:.6g} "
          f"seconds={solved.seconds:.3g}")
    assert ref == pytest.approx(0.5775, abs=5e-4)
    assert kl == pytest.approx(ref, rel=0.02)
    assert ov == pytest.approx(BOUND, rel=0.005)
    assert solved.converged and solved.method == "moving"


def test_divergence_estimate_matches_quadrature(solved):
    kl, _ = quadrature_kl(solved)
    assert solved.objective == pytest.approx(kl, rel=1e-3)


def test_obstacle_pushes_the_mass_where_the_prior_has_no_samples():
    """One free agent, prior N(0, 0.1^2), 512 samples, kernel std 0.02, against a fixed
    Gaussian obstacle N(0, 0.08^2) (one particle of that width) at overlap bound 0.03, 1 %
    of the prior's: the exact optimum ``p ∝ pbar exp(-lam N(x; 0, 0.08^2))`` puts almost
    all its mass beyond two prior deviations, where 25 of the 512 samples lie."""
    s, so, bound = 0.1, 0.08, 0.03
    prior = _gauss(0.0, s)
    init = eds.ParticlePreference.from_preference(prior, N, generator=torch.Generator()
                                                  .manual_seed(0), bandwidth=H)
    obstacle = eds.ParticlePreference(torch.zeros(1, 1, 1, dtype=F64), None, so)
    problem = eds.CouplingProblem([obstacle, prior], init=[obstacle, init], max_overlap=bound,
                                  optimize=["fixed", "weights+positions"])
    moved = eds.solve(problem, method="moving")
    reweighted = eds.solve(eds.CouplingProblem([obstacle, prior], init=[obstacle, init],
                                               max_overlap=bound, optimize=["fixed", "weights"]),
                           method="dual")
    x = np.linspace(-1.5, 1.5, 30001)
    dx = x[1] - x[0]
    base = stats.norm.pdf(x, 0, s) * dx
    base /= base.sum()
    wall = stats.norm.pdf(x, 0, so)
    exact, _ = block_optimum(base, wall, bound)
    lam = optimize.brentq(lambda v: math.log(_tilt(base, wall, v) @ wall / bound), 0, 1e4)
    far = np.abs(x) > 2 * s
    samples = float((init.particles[0, :, 0].abs() > 2 * s).double().mean())
    out = {}
    for name, res in (("moved", moved), ("reweighted", reweighted)):
        p = _kde(res.preferences[1], x)
        kl = float(np.sum(p * np.log(np.maximum(p, 1e-300) / stats.norm.pdf(x, 0, s))) * dx)
        out[name] = (kl, float(np.sum(p * wall) * dx))
    print(f"obstacle: exact={exact:.6g} moved={out['moved']} reweighted={out['reweighted']} "
          f"optimum mass far={_tilt(base, wall, lam)[far].sum():.4g} samples far={samples:.4g}")
    assert _tilt(base, wall, lam)[far].sum() > 0.99 and samples < 0.05
    assert out["moved"][0] == pytest.approx(exact, rel=0.02)
    assert out["moved"][1] == pytest.approx(bound, rel=0.005)
    assert out["moved"][0] < out["reweighted"][0]
    assert moved.objective == pytest.approx(out["moved"][0], rel=1e-3)


def _tilt(base: np.ndarray, c: np.ndarray, lam: float) -> np.ndarray:
    a = np.log(base) - lam * c
    w = np.exp(a - a.max())
    return w / w.sum()


def test_tight_bound_two_agents():
    """Bound 0.02 (1 % of the priors' overlap): the unrestricted optimum splits the line
    (agent 1 on an interval, agent 2 on both sides of it). The moved particles come within
    1 % of the best kernel density of their width and below the weights-only optimum of the
    same samples (the start's tilt iteration alone ended above it: 1.05 against 0.91)."""
    bound = 0.02
    problem = _problem(bound=bound)
    moved = eds.solve(problem, method="moving")
    kl, ov = quadrature_kl(moved)
    weights = eds.solve(eds.CouplingProblem(problem.priors, init=problem.init,
                                            max_overlap=bound), method="dual")
    kl_w, _ = quadrature_kl(weights)
    ref, floor = best_optimum(bound), kernel_optimum(bound, H)
    print(f"tight: moving kl={kl:.6g} weights kl={kl_w:.6g} grid optimum={ref:.6g} "
          f"kernel-restricted={floor:.6g} ({floor / ref - 1:+.4f}) "
          f"seconds={moved.seconds:.3g}")
    assert ref == pytest.approx(0.7847, abs=1e-3)
    assert ov == pytest.approx(bound, rel=0.005)
    assert kl < kl_w
    assert kl <= 1.01 * floor
    assert floor > 1.02 * ref  # the 2 % of the unrestricted optimum is out of reach here


def test_steps_are_solved_alone():
    """Two steps (the reference problem and a shifted, tighter one) solved together give
    each step's solution alone: the same KL by quadrature, to the stopping rule's 1e-3."""
    g = torch.Generator().manual_seed(1)
    means = torch.tensor([[[M1], [M1 + 1.0]], [[M2], [M2 + 1.0]]], dtype=F64)  # (A, T, 1)
    sds = (S1, S2)
    priors = [eds.GaussianPreference(means[a], torch.full((2, 1, 1), sds[a] ** 2, dtype=F64))
              for a in range(2)]
    init = [eds.ParticlePreference.from_preference(p, 256, generator=g, bandwidth=H)
            for p in priors]
    bounds = torch.tensor([0.2, 0.1], dtype=F64)
    both = eds.solve(eds.CouplingProblem(priors, init=init, max_overlap=bounds,
                                         optimize=["weights+positions"] * 2), method="moving")
    x = np.linspace(-2.5, 3.6, 20001)
    dx = x[1] - x[0]

    def step_kl(result, t, k):
        out = 0.0
        for a, q in enumerate(result.preferences):
            p = _kde(q, x, k)
            lp = stats.norm.logpdf(x, float(means[a, t, 0]), sds[a])
            out += float(np.sum(p * (np.log(np.maximum(p, 1e-300)) - lp)) * dx)
        return out

    for t in range(2):
        one = [eds.ParticlePreference(q.particles[t:t + 1], q.log_weights[t:t + 1],
                                      q.bandwidth[t:t + 1]) for q in init]
        pri = [eds.GaussianPreference(p.mean()[t:t + 1], p.covariance()[t:t + 1])
               for p in priors]
        alone = eds.solve(eds.CouplingProblem(pri, init=one, max_overlap=float(bounds[t]),
                                              optimize=["weights+positions"] * 2),
                          method="moving")
        assert float(eds.overlap(*both.preferences)[t]) == pytest.approx(float(bounds[t]),
                                                                         rel=1e-3)
        assert step_kl(both, t, t) == pytest.approx(step_kl(alone, t, 0), rel=1e-3)


def test_deterministic():
    a = eds.solve(_problem(), method="moving", max_iter=6)
    b = eds.solve(_problem(), method="moving", max_iter=6)
    assert a.objective == b.objective
    for p, q in zip(a.preferences, b.preferences, strict=True):
        assert torch.equal(p.particles, q.particles) and torch.equal(p.log_weights,
                                                                     q.log_weights)


def test_particle_priors_and_auto():
    """``optimize="weights+positions"`` particle problems without motion or walls go to
    ``method="moving"`` by default."""
    problem = _problem(particle_priors=True)
    assert pick_method(problem) == "moving"
    res = eds.solve(problem, max_iter=12)
    assert res.method == "moving"
    assert float(eds.overlap(*res.preferences)) == pytest.approx(BOUND, rel=0.005)


# -- 2-D: door A or door B --------------------------------------------------------------------

DOOR_STEPS = torch.tensor([-0.6, -0.3, 0.0], dtype=F64)  # x of the robot at each step
DOOR_Y, DOOR_SD, DOOR_H, DOOR_N = 0.5, 0.15, 0.08, 48


def _door_problem(mode: str):
    """Three steps toward a wall at ``x = 0`` with doors at ``y = +-0.5``: the robot's prior
    is door A or door B (a two-component mixture per step), the person comes the other way
    through door A; 48 samples per agent, kernel std 0.08, bound 5 % of the priors' largest
    overlap."""
    T = DOOR_STEPS.numel()
    y = torch.tensor([DOOR_Y, -DOOR_Y], dtype=F64)
    robot_means = torch.stack([torch.stack([DOOR_STEPS, torch.full_like(DOOR_STEPS, v)], -1)
                               for v in y], 1)  # (T, 2, 2)
    cov = DOOR_SD**2 * torch.eye(2, dtype=F64)
    robot = eds.GaussianMixturePreference(robot_means, cov.expand(T, 2, 2, 2))
    person = eds.GaussianPreference(
        torch.stack([-DOOR_STEPS, torch.full_like(DOOR_STEPS, DOOR_Y)], -1), cov.expand(T, 2, 2))
    g = torch.Generator().manual_seed(0)
    init = [eds.ParticlePreference.from_preference(p, DOOR_N, generator=g, bandwidth=DOOR_H)
            for p in (robot, person)]
    bound = 0.05 * float(eds.overlap(robot, person).max())
    return eds.CouplingProblem([robot, person], init=init, max_overlap=bound,
                               optimize=[mode] * 2), bound


def _grid_2d(result, problem) -> list[tuple[float, float]]:
    """Per step: ``sum_i KL(p_i || pbar_i)`` of the kernel densities and their overlap, by
    quadrature on a 401 x 401 grid over ``[-2, 2]^2``."""
    u = np.linspace(-2.0, 2.0, 401)
    dx = u[1] - u[0]
    gx, gy = np.meshgrid(u, u, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], -1)
    T = problem.T
    out = []
    for t in range(T):
        kl, dens = 0.0, []
        for q, prior in zip(result.preferences, problem.priors, strict=True):
            c, w, h = q.particles[t].numpy(), q.weights[t].numpy(), float(q.bandwidth[t])
            d2 = ((pts[:, None, :] - c[None]) ** 2).sum(-1)
            p = (w[None] * np.exp(-0.5 * d2 / h**2)).sum(1) / (2 * math.pi * h * h)
            lp = prior.log_prob(torch.as_tensor(pts)[None].expand(T, -1, -1))[t].numpy()
            m = p > 0
            kl += float(np.sum(p[m] * (np.log(p[m]) - lp[m])) * dx * dx)
            dens.append(p)
        out.append((kl, float(np.sum(dens[0] * dens[1]) * dx * dx)))
    return out


def test_door_a_or_door_b_2d():
    """With few samples, moving particles reach a lower divergence than reweighting them,
    at the same safety, judged on a fine grid at every step."""
    moving_problem, bound = _door_problem("weights+positions")
    weights_problem, _ = _door_problem("weights")
    moved = eds.solve(moving_problem, method="moving")
    reweighted = eds.solve(weights_problem, method="dual")
    assert moved.method == "moving"
    a, b = _grid_2d(moved, moving_problem), _grid_2d(reweighted, weights_problem)
    print("door: moving", [(round(k, 4), round(o / bound, 4)) for k, o in a],
          "reweighting", [(round(k, 4), round(o / bound, 4)) for k, o in b],
          f"seconds={moved.seconds:.3g}")
    for (kl_m, ov_m), (kl_w, ov_w) in zip(a, b, strict=True):
        assert ov_m <= bound * (1 + 2e-3) and ov_w <= bound * (1 + 2e-3)
        assert kl_m < kl_w
    assert a[-1][1] == pytest.approx(bound, rel=2e-3)  # the door step is on the bound
    assert moved.objective == pytest.approx(sum(k for k, _ in a), rel=1e-3)


# -- refusals --------------------------------------------------------------------------------


def test_refuses_smoothness():
    p1, p2 = _gauss(0.0, 0.1), _gauss(0.5, 0.1)
    init = [eds.ParticlePreference.from_preference(p, 16, generator=torch.Generator()
                                                   .manual_seed(0), bandwidth=0.02)
            for p in (p1, p2)]
    problem = eds.CouplingProblem([p1, p2], init=init, max_overlap=0.5,
                                  optimize=["weights+positions"] * 2, smoothness=1.0)
    with pytest.raises(ValueError, match="does not take"):
        eds.solve(problem, method="moving")


def test_refuses_three_dimensions():
    prior = eds.GaussianPreference(torch.zeros(1, 3, dtype=F64), torch.eye(3, dtype=F64)[None])
    init = eds.ParticlePreference.from_preference(prior, 8, generator=torch.Generator()
                                                  .manual_seed(0), bandwidth=0.1)
    problem = eds.CouplingProblem([prior, prior], init=[init, init], max_overlap=0.01,
                                  optimize=["weights+positions"] * 2)
    with pytest.raises(ValueError, match="d = 3"):
        eds.solve(problem, method="moving")
    assert pick_method(problem) == "al"
