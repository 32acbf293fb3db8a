"""Tests for ergodic_dso.solvers.al: the augmented Lagrangian against independent references.

References, written here in numpy/scipy independently of the library's formulas:

* the Gaussian-restricted 1-D problem (closed-form KL and overlap) solved by scipy SLSQP
  with exact gradients from several starts;
* the unrestricted 1-D and 2-D problems on a fine grid, from the stationarity condition
  ``p_i ∝ pbar_i exp(-lambda p_j)``: a coupled fixed point for each ``lambda`` and a root in
  ``lambda`` that puts the overlap on the bound;
* for weights-only particles, a KKT certificate on the particles' own kernel matrix: each
  agent's weights must be the (convex) block optimum given the other's, and both blocks
  must share one multiplier.

Tolerances, and why:

* Gaussian solver vs SLSQP: 1e-4 in objective (measured 1e-9 to 1e-7), 1e-3 in the means
  and standard deviations;
* particles against their own optimum: 2e-4 relative per agent (the constraint is met to
  ``tol = 1e-4`` relative, which moves the objective by ~lambda * 1e-4), 1e-2 relative
  between the two multipliers;
* particles against the unrestricted grid optimum, 1-D: the kernel bandwidth inflates every
  overlap, a bias of the representation, measured with noise-free (quantile) particles:
  +1.6 % at 0.05 x the prior's spread, +5.6 % at the library default 0.1, +29 % at Scott's
  rule (1000 particles). The design notes' 2 % holds at 0.05 x spread (asserted) but not at the
  0.1 default (a strict xfail that records the gap). 2000 random prior samples add a
  sampling error of ~3-5 % per seed (sd over seeds), checked in the mean over three seeds;
* 2-D, particles against the Gaussian solver: the unrestricted optimum is not Gaussian
  (here 24 % lower in objective, means up to 0.21 std and covariances up to 0.25 std^2 away
  from the Gaussian optimum's, measured on the grid in the test), so the particle plan is
  checked tightly against the grid optimum (noise-free Sobol particles: 8 % in objective,
  0.08 std in means, 0.12 std^2 in covariances) and against the Gaussian plan within the
  grid's own gap plus that error (0.3 std, 0.4 std^2);
* constraints: ``max_violation <= tol`` for solve()'s default ``tol = 1e-4``, and the
  constraints re-measured with the public ``overlap`` and ``wall_mass``;
* warm start (shifted preferences and shifted multipliers): fewer inner iterations and
  evaluations than a cold start, the same objective to 1e-6 relative;
* float32 against float64: 1e-4 relative in objective, 1e-4 in means and covariances
  (float32 round-off through ~100 L-BFGS steps; measured 1e-7 in objective).

Known gap, recorded as a strict xfail: with an initial penalty of 10 (solve()'s default
when this was written) a weights-only particle solve can stop ("converged") above its
optimum; ``penalty=1`` does not.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import optimize, stats

import ergodic_dso as eds
from ergodic_dso.distributions.particles import PRIOR_BANDWIDTH_FRACTION

# One intra-op thread for the reference computations too (see the ``single_thread``
# fixture); solve() itself runs single-threaded by default.
pytestmark = pytest.mark.usefixtures("single_thread")

F64 = torch.float64
TOL = 1e-4  # solve()'s default tolerance on the relative constraint violation


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().to("cpu", F64).numpy()


def _report(**values) -> None:
    """Measured numbers, shown with ``pytest -s``."""
    print(" ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}" for k, v in
                   values.items()))


# -- independent references --------------------------------------------------------------


def coupled_optimum(base1, base2, matvec, rmatvec, bound, tol=1e-13):
    """``min KL(w1 || base1) + KL(w2 || base2)`` s.t. ``w1 . K w2 <= bound`` over two
    probability vectors, from the stationarity conditions

        w1 ∝ base1 exp(-lam K w2),   w2 ∝ base2 exp(-lam K^T w1),

    solved as a fixed point for each ``lam`` (warm-started from the last one) with ``lam``
    the root of ``log(w1 . K w2 / bound)`` (``lam = 0`` if the bases meet the bound).
    On a grid of spacing ``dx`` (``w = p dx``), ``K = I / dx`` gives the unrestricted
    problem; with the particles' kernel matrix, the weights-only particle problem.

    Returns ``(objective, lam, w1, w2)``.
    """
    state = {"w2": base2.copy()}
    lb1, lb2 = np.log(base1), np.log(base2)

    def fixed_point(lam):
        w2 = state["w2"]
        for _ in range(20000):
            a = lb1 - lam * matvec(w2)
            w1 = np.exp(a - a.max())
            w1 /= w1.sum()
            a = lb2 - lam * rmatvec(w1)
            new = np.exp(a - a.max())
            new /= new.sum()
            done = np.abs(new - w2).max() <= tol * new.max()
            w2 = new
            if done:
                break
        state["w2"] = w2
        return w1, w2

    def log_ratio(lam):
        w1, w2 = fixed_point(lam)
        return math.log(w1 @ matvec(w2) / bound)

    lam = 0.0 if log_ratio(0.0) <= 0 else optimize.brentq(log_ratio, 0.0, 200.0, xtol=1e-11)
    w1, w2 = fixed_point(lam)
    return _kl_weights(w1, base1) + _kl_weights(w2, base2), lam, w1, w2


def _kl_weights(w, base):
    m = w > 0
    return float(np.sum(w[m] * np.log(w[m] / base[m])))


def block_optimum(base, c, bound):
    """``min_w KL(w || base)`` s.t. ``w . c <= bound``: ``w ∝ base exp(-lam c)``, ``lam``
    by a root. Returns ``(objective, lam)``."""

    def weights(lam):
        a = np.log(base) - lam * c
        w = np.exp(a - a.max())
        return w / w.sum()

    def log_ratio(lam):
        return math.log(weights(lam) @ c / bound)

    lam = 0.0 if log_ratio(0.0) <= 0 else optimize.brentq(log_ratio, 0.0, 1e4, xtol=1e-12)
    return _kl_weights(weights(lam), base), lam


def kernel_matrix_1d(p: eds.ParticlePreference, q: eds.ParticlePreference, t: int = 0):
    """``N(x_n - y_m; 0, h_p^2 + h_q^2)`` written out in numpy, ``(N, M)``."""
    x, y = _np(p.particles[t, :, 0]), _np(q.particles[t, :, 0])
    var = float(p.bandwidth[t]) ** 2 + float(q.bandwidth[t]) ** 2
    return np.exp(-((x[:, None] - y[None, :]) ** 2) / (2 * var)) / math.sqrt(2 * math.pi * var)


def kkt_certificate(res: eds.SolveResult, bound: float, t: int = 0):
    """Is a two-agent weights-only particle solution a KKT point of its own problem?

    Each agent's weights must be the block optimum given the other's (a convex problem,
    solved in :func:`block_optimum`), and both blocks must share one multiplier. Returns
    ``(block objectives, block multipliers, the solution's per-agent objectives)``.
    """
    p, q = res.preferences
    K = kernel_matrix_1d(p, q, t)
    w, v = _np(p.weights[t]), _np(q.weights[t])
    u1, u2 = np.full(p.N, 1.0 / p.N), np.full(q.N, 1.0 / q.N)
    f1, lam1 = block_optimum(u1, K @ v, bound)
    f2, lam2 = block_optimum(u2, K.T @ w, bound)
    return (f1, f2), (lam1, lam2), (_kl_weights(w, u1), _kl_weights(v, u2))


# -- the 1-D reference problem -----------------------------------------------------------

M1, S1, M2, S2 = 0.0, 0.1, 0.1, 0.2  # the priors N(0, 0.1^2) and N(0.1, 0.2^2)
FRACTION = 0.2  # the overlap bound, as a fraction of the priors' overlap


def kl_gauss_1d(m, s, m0, s0):
    return math.log(s0 / s) + (s * s + (m - m0) ** 2) / (2 * s0 * s0) - 0.5


def overlap_gauss_1d(m1, s1, m2, s2):
    v = s1 * s1 + s2 * s2
    return math.exp(-((m1 - m2) ** 2) / (2 * v)) / math.sqrt(2 * math.pi * v)


def gauss_1d(means, stds, dtype=F64) -> eds.GaussianPreference:
    m = torch.as_tensor(means, dtype=F64).reshape(-1, 1)
    s = torch.as_tensor(stds, dtype=F64).reshape(-1).expand(m.shape[0])
    return eds.GaussianPreference(m.to(dtype), (s**2).reshape(-1, 1, 1).to(dtype))


def slsqp_gauss_1d(m1, s1, m2, s2, bound, starts):
    """The Gaussian-restricted problem in ``z = (mean_1, log std_1, mean_2, log std_2)`` by
    SLSQP with exact gradients; the best feasible point over ``starts``."""
    m0, s0 = np.array([m1, m2]), np.array([s1, s2])

    def f(z):
        m, ls = z[[0, 2]], z[[1, 3]]
        val = np.sum(np.log(s0) - ls + (np.exp(2 * ls) + (m - m0) ** 2) / (2 * s0**2) - 0.5)
        grad = np.empty(4)
        grad[[0, 2]] = (m - m0) / s0**2
        grad[[1, 3]] = -1 + np.exp(2 * ls) / s0**2
        return val, grad

    def c(z):  # log bound - log overlap >= 0
        dm, v = z[0] - z[2], math.exp(2 * z[1]) + math.exp(2 * z[3])
        return math.log(bound) + dm * dm / (2 * v) + 0.5 * math.log(2 * math.pi * v)

    def c_jac(z):
        dm, v = z[0] - z[2], math.exp(2 * z[1]) + math.exp(2 * z[3])
        dv = -dm * dm / (2 * v * v) + 1 / (2 * v)
        return np.array([dm / v, dv * 2 * math.exp(2 * z[1]), -dm / v,
                         dv * 2 * math.exp(2 * z[3])])

    best = None
    for z0 in starts:
        r = optimize.minimize(f, z0, jac=True, method="SLSQP",
                              constraints=[{"type": "ineq", "fun": c, "jac": c_jac}],
                              options={"ftol": 1e-15, "maxiter": 1000})
        if c(r.x) > -1e-10 and (best is None or r.fun < best.fun):
            best = r
    assert best is not None
    return best


def _slsqp_starts(m1, s1, m2, s2, rng):
    out = [(m1, math.log(s1), m2, math.log(s2)),
           (m1 - s1, math.log(s1 / 2), m2 + s2, math.log(s2 / 2)),
           (m1 + s1, math.log(s1 / 2), m2 - s2, math.log(s2 / 2))]
    for _ in range(3):
        out.append((m1 + s1 * rng.normal(), math.log(s1) - rng.uniform(0, 1),
                    m2 + s2 * rng.normal(), math.log(s2) - rng.uniform(0, 1)))
    return out


@functools.cache
def grid_optimum_1d(m1=M1, s1=S1, m2=M2, s2=S2, fraction=FRACTION):
    """The unrestricted 1-D optimum on a grid of 3101 points over ``[-1.5, 1.6]`` (the
    densities are below 1e-20 at the ends; halving the spacing changes the objective by
    less than 1e-12)."""
    x = np.linspace(-1.5, 1.6, 3101)
    dx = x[1] - x[0]
    b1, b2 = stats.norm.pdf(x, m1, s1), stats.norm.pdf(x, m2, s2)
    bound = fraction * overlap_gauss_1d(m1, s1, m2, s2)
    obj, lam, w1, w2 = coupled_optimum(b1 / b1.sum(), b2 / b2.sum(), lambda v: v / dx,
                                       lambda v: v / dx, bound)
    return obj, lam, bound


def _bound_1d():
    return FRACTION * overlap_gauss_1d(M1, S1, M2, S2)


@functools.cache
def gaussian_solve_1d():
    p1, p2 = gauss_1d([M1], [S1]), gauss_1d([M2], [S2])
    return eds.solve(eds.CouplingProblem([p1, p2], max_overlap=_bound_1d()), method="al")


def quantile_particles_1d(m, s, n, bandwidth):
    """Noise-free "samples": the prior's quantiles at ``(k + 1/2) / n``."""
    z = stats.norm.ppf((np.arange(n) + 0.5) / n)
    x = torch.as_tensor(m + s * z, dtype=F64).reshape(1, n, 1)
    return eds.ParticlePreference(x, None, bandwidth)


@functools.cache
def particle_solve_1d(kind: str, bandwidth, seed: int = 0, n: int = 2000):
    """A weights-only particle solve of the 1-D problem.

    ``kind="random"``: ``ParticlePreference.from_preference`` with a seeded generator;
    ``bandwidth="prior"`` is its default (``PRIOR_BANDWIDTH_FRACTION`` x the prior's
    spread), ``"scott"`` Scott's rule. ``kind="quantile"``: noise-free quantile particles
    with bandwidth ``bandwidth`` x spread (or ``"scott"``).
    """
    p1, p2 = gauss_1d([M1], [S1]), gauss_1d([M2], [S2])
    if kind == "random":
        g = torch.Generator().manual_seed(seed)
        init = [eds.ParticlePreference.from_preference(p, n, generator=g, bandwidth=bandwidth)
                for p in (p1, p2)]
    else:
        init = [quantile_particles_1d(m, s, n, bandwidth if bandwidth == "scott" else
                                      bandwidth * s) for m, s in ((M1, S1), (M2, S2))]
    t0 = time.perf_counter()
    res = eds.solve(eds.CouplingProblem([p1, p2], init=init, max_overlap=_bound_1d()), method="al")
    return res, time.perf_counter() - t0


# -- 1. the 1-D reference problem --------------------------------------------------------


@pytest.mark.parametrize("T", [1, 3])
def test_gaussian_solver_matches_slsqp_1d(T):
    """Gaussian ``mean+cov`` optimum = SLSQP on the closed forms, per step (the steps are
    independent). At ``T = 3`` the human's prior moves across the robot's."""
    m2s = [M2] if T == 1 else [0.3, 0.1, -0.05]
    s2s = [S2] if T == 1 else [0.2, 0.25, 0.15]
    p1, p2 = gauss_1d([M1] * T, [S1] * T), gauss_1d(m2s, s2s)
    bounds = [FRACTION * overlap_gauss_1d(M1, S1, m, s) for m, s in zip(m2s, s2s, strict=True)]
    np.testing.assert_allclose(_np(eds.overlap(p1, p2)) * FRACTION, bounds, rtol=1e-12)
    res = eds.solve(eds.CouplingProblem([p1, p2], max_overlap=torch.tensor(bounds)), method="al")
    assert res.converged and res.max_violation <= TOL
    rng = np.random.default_rng(0)
    want = recomputed = 0.0
    for t, (m, s, b) in enumerate(zip(m2s, s2s, bounds, strict=True)):
        ref = slsqp_gauss_1d(M1, S1, m, s, b, _slsqp_starts(M1, S1, m, s, rng))
        want += ref.fun
        got = [float(res.preferences[0].mean()[t, 0]),
               math.sqrt(float(res.preferences[0].covariance()[t, 0, 0])),
               float(res.preferences[1].mean()[t, 0]),
               math.sqrt(float(res.preferences[1].covariance()[t, 0, 0]))]
        ref_x = [ref.x[0], math.exp(ref.x[1]), ref.x[2], math.exp(ref.x[3])]
        np.testing.assert_allclose(got, ref_x, atol=1e-3)
        # The solver's point, re-evaluated with the closed forms written here.
        recomputed += kl_gauss_1d(got[0], got[1], M1, S1) + kl_gauss_1d(got[2], got[3], m, s)
        assert overlap_gauss_1d(*got) <= b * (1 + TOL)
    _report(T=T, solver=res.objective, slsqp=want, diff=res.objective - want)
    assert res.objective == pytest.approx(recomputed, rel=1e-10)
    assert res.objective == pytest.approx(want, abs=1e-4)


def test_grid_reference_1d_is_consistent():
    """The grid optimum meets the bound, beats the Gaussian optimum, and its multiplier
    matches a finer grid."""
    obj, lam, bound = grid_optimum_1d()
    gauss = gaussian_solve_1d().objective
    _report(grid=obj, lam=lam, gaussian=gauss)
    assert 0 < obj < gauss
    x = np.linspace(-1.5, 1.6, 6201)
    dx = x[1] - x[0]
    b1, b2 = stats.norm.pdf(x, M1, S1), stats.norm.pdf(x, M2, S2)
    fine = coupled_optimum(b1 / b1.sum(), b2 / b2.sum(), lambda v: v / dx, lambda v: v / dx,
                           bound)
    assert fine[0] == pytest.approx(obj, rel=1e-9)
    assert fine[1] == pytest.approx(lam, rel=1e-7)
    w1, w2 = fine[2], fine[3]
    assert float(w1 @ w2 / dx) == pytest.approx(bound, rel=1e-9)


@pytest.mark.parametrize("bandwidth", ["prior", "scott"])
def test_particle_solver_reaches_its_own_optimum_1d(bandwidth):
    """Weights-only particles: the solution is a KKT point of the particle problem (block
    optimal with one shared multiplier), with the constraint active."""
    res, seconds = particle_solve_1d("random", bandwidth)
    assert res.converged and res.max_violation <= TOL
    bound = _bound_1d()
    (f1, f2), (lam1, lam2), (g1, g2) = kkt_certificate(res, bound)
    _report(bandwidth=bandwidth, objective=res.objective, block=f1 + f2, lam1=lam1, lam2=lam2,
            inner=res.inner_iterations, seconds=seconds)
    assert res.objective == pytest.approx(g1 + g2, rel=1e-10)
    assert g1 == pytest.approx(f1, rel=2e-4, abs=2e-4 * res.objective)
    assert g2 == pytest.approx(f2, rel=2e-4, abs=2e-4 * res.objective)
    assert lam1 == pytest.approx(lam2, rel=1e-2)
    assert float(eds.overlap(*res.preferences)[0]) == pytest.approx(bound, rel=2 * TOL)


def _noise_free_gap(fraction):
    res, seconds = particle_solve_1d("quantile", fraction, n=1000)
    if not (res.converged and res.max_violation <= TOL):  # not an AssertionError (xfail)
        pytest.fail(f"quantile particles, bandwidth {fraction}: {res}")
    grid = grid_optimum_1d()[0]
    return res.objective / grid - 1.0, res, seconds


def test_particle_solver_within_2pct_of_grid_optimum_at_half_default_bandwidth():
    """Noise-free (quantile) particles with a bandwidth of 0.05 x the prior's spread: the
    weights-only optimum is within 2 % of the unrestricted optimum (measured +1.6 %)."""
    gap, res, seconds = _noise_free_gap(0.05)
    _report(fraction=0.05, gap=gap, objective=res.objective, seconds=seconds)
    assert 0.0 <= gap <= 0.02


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "docs/design.md quotes 2 % above the exact optimum at 0.1 x the prior's spread; "
    "with noise-free quantile particles the bandwidth alone costs +5.6 % (0.05 x spread: "
    "+1.6 %), so 2 % is not reached at the library's default PRIOR_BANDWIDTH_FRACTION = 0.1"))
def test_particle_solver_within_2pct_of_grid_optimum_at_default_bandwidth():
    gap, res, seconds = _noise_free_gap(PRIOR_BANDWIDTH_FRACTION)
    _report(fraction=PRIOR_BANDWIDTH_FRACTION, gap=gap, objective=res.objective)
    assert gap <= 0.02


def test_random_particles_against_grid_and_gaussian_optimum_1d():
    """``from_preference`` particles (2000 per agent, three seeds, default bandwidth):

    * the mean gap to the grid optimum agrees with the noise-free bandwidth bias within
      three standard errors of the mean;
    * no seed is worse than the Gaussian optimum by more than three sampling standard
      deviations (the particles represent more than Gaussians: they are far better);
    * Scott's bandwidth, on the same samples, is markedly worse (docs/design.md: ~22 % vs ~2 %).
    """
    grid = grid_optimum_1d()[0]
    gauss = gaussian_solve_1d().objective
    objs = []
    for seed in range(3):
        res, _ = particle_solve_1d("random", "prior", seed=seed)
        assert res.converged and res.max_violation <= TOL
        objs.append(res.objective)
    objs = np.array(objs)
    gaps = objs / grid - 1
    sd = float(np.std(objs, ddof=1))
    bias, _, _ = _noise_free_gap(PRIOR_BANDWIDTH_FRACTION)
    scott, _ = particle_solve_1d("random", "scott", seed=0)
    assert scott.converged and scott.max_violation <= TOL
    scott_gap = scott.objective / grid - 1
    scott_bias, _, _ = _noise_free_gap("scott")
    _report(grid=grid, gaussian=gauss, gaps=np.round(gaps, 4).tolist(), sd_rel=sd / grid,
            noise_free_bias=bias, scott_gap_seed0=scott_gap, scott_noise_free=scott_bias)
    assert abs(float(gaps.mean()) - bias) <= 3 * sd / math.sqrt(len(objs)) / grid
    assert np.all(objs <= gauss + 3 * sd)
    assert scott_gap > gaps[0] + 0.05 and scott_gap > 0.1
    assert scott_bias > 3 * bias


def _tight_problem_1d(seed=5, n=1000, fraction=0.05):
    p1, p2 = gauss_1d([M1], [S1]), gauss_1d([M2], [S2])
    g = torch.Generator().manual_seed(seed)
    init = [eds.ParticlePreference.from_preference(p, n, generator=g) for p in (p1, p2)]
    bound = fraction * overlap_gauss_1d(M1, S1, M2, S2)
    return eds.CouplingProblem([p1, p2], init=init, max_overlap=bound), bound


def _assert_kkt(res, bound):
    (f1, f2), (lam1, lam2), (g1, g2) = kkt_certificate(res, bound)
    _report(objective=res.objective, block=f1 + f2, lam1=lam1, lam2=lam2,
            evaluations=res.evaluations, status=res.status)
    if not (res.converged and res.max_violation <= TOL):  # not an AssertionError (xfail)
        pytest.fail(f"not converged: {res}")
    assert g1 == pytest.approx(f1, rel=2e-4, abs=2e-4 * res.objective)
    assert g2 == pytest.approx(f2, rel=2e-4, abs=2e-4 * res.objective)
    assert lam1 == pytest.approx(lam2, rel=1e-2)


def test_particle_solver_tight_bound_with_unit_initial_penalty():
    """A tighter bound (0.05 x the priors' overlap): with ``penalty=1`` the solution is a
    KKT point of the particle problem (measured: exact, in ~360 evaluations)."""
    problem, bound = _tight_problem_1d()
    _assert_kkt(eds.solve(problem, penalty=1.0, method="al"), bound)


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "initial penalty 10 (solve()'s default when written): the first L-BFGS step from the "
    "prior overshoots deep into the feasible set and drives many weights to ~0, where their "
    "gradients (proportional to the weights) vanish; the solve reports 'converged' 1.3 % "
    "above the particle problem's optimum, the two agents' multipliers disagreeing (1.61 vs "
    "1.50). penalty=1 reaches it exactly"))
def test_particle_solver_tight_bound_with_penalty_10():
    problem, bound = _tight_problem_1d()
    _assert_kkt(eds.solve(problem, penalty=10.0, method="al"), bound)


# -- 2. two dimensions -------------------------------------------------------------------

STD = 0.3
P_COLL = 0.1
RADIUS = 0.3


def head_on(T=6, dtype=F64, device="cpu", std=STD, offset=0.15, step=0):
    """Robot (1.0 m/s, rightwards) and human (1.2 m/s, leftwards) walking head-on, 0.3 m
    apart laterally, crossing near step 5 of 6 (``dt = 0.2 s``). ``step`` starts both one
    or more steps further along their straight lines (the next planning call's priors)."""
    dt = 0.2
    robot = eds.GaussianPreference.straight_line(
        torch.tensor([-1.1 + 1.0 * dt * step, -offset]), torch.tensor([5.0, -offset]), 1.0,
        dt, T, std=std, dtype=dtype, device=device)
    human = eds.GaussianPreference.straight_line(
        torch.tensor([1.1 - 1.2 * dt * step, offset]), torch.tensor([-5.0, offset]), 1.2,
        dt, T, std=std, dtype=dtype, device=device)
    return [robot, human]


def corridor(dtype=F64, device="cpu"):
    """Two wall blocks that narrow the crossing to ``|y| < 0.6`` for ``|x| < 0.6``."""
    boxes = torch.tensor([[[-0.6, 0.6], [0.6, 1.5]], [[-0.6, -1.5], [0.6, -0.6]]])
    return eds.Walls(boxes.to(dtype=dtype, device=device))


def sobol_particles(prior: eds.GaussianPreference, n: int, seed: int = 0):
    """Low-discrepancy "samples" of a Gaussian prior (scrambled Sobol points through the
    normal quantile, the same points at every step), with the library's default bandwidth
    rule ``PRIOR_BANDWIDTH_FRACTION x sqrt(tr Cov / d)``: particles whose moments carry
    ~1/n instead of ~1/sqrt(n) sampling error."""
    u = torch.quasirandom.SobolEngine(prior.d, scramble=True, seed=seed).draw(n, dtype=F64)
    z = torch.special.ndtri(u.clamp(1e-12, 1 - 1e-12)).to(prior.dtype)
    x = prior.mean()[:, None, :] + (prior.cholesky[:, None] @ z[None, :, :, None]).squeeze(-1)
    h = PRIOR_BANDWIDTH_FRACTION * torch.sqrt(prior.flexibility() / prior.d)
    return eds.ParticlePreference(x, None, h)


def grid_optimum_2d(priors, bound):
    """The unrestricted two-agent optimum per step on a 221 x 161 grid over
    ``[-2.2, 2.2] x [-1.6, 1.6]`` (spacing 0.02 m, 1/15 of the spread; the priors' mass
    outside is below 1e-5). Returns the objective and per-step means ``(A, T, 2)`` and
    covariances ``(A, T, 2, 2)``."""
    xs, ys = np.linspace(-2.2, 2.2, 221), np.linspace(-1.6, 1.6, 161)
    X, Y = (a.ravel() for a in np.meshgrid(xs, ys, indexing="ij"))
    pts = np.stack([X, Y], -1)
    area = (xs[1] - xs[0]) * (ys[1] - ys[0])
    T = priors[0].T
    means, covs = np.zeros((2, T, 2)), np.zeros((2, T, 2, 2))
    total = 0.0
    for t in range(T):
        base = []
        for p in priors:
            dens = stats.multivariate_normal(_np(p.mean()[t]), _np(p.covariance()[t])).pdf(pts)
            base.append(dens / dens.sum())
        obj, _, w1, w2 = coupled_optimum(base[0], base[1], lambda v: v / area,
                                         lambda v: v / area, float(bound[t]), tol=1e-10)
        total += obj
        for i, w in enumerate((w1, w2)):
            means[i, t] = w @ pts
            c = pts - means[i, t]
            covs[i, t] = (w[:, None] * c).T @ c
    return total, means, covs


def _moments(prefs):
    return (np.stack([_np(p.mean()) for p in prefs]),
            np.stack([_np(p.covariance()) for p in prefs]))


def test_particle_solver_agrees_with_gaussian_solver_2d():
    """Head-on in 2-D, Gaussian priors. Objective, weighted means and covariances of the
    weights-only particle solution against (i) the unrestricted grid optimum, which it
    approximates, and (ii) the Gaussian solver's plan, within the gap between the exact
    unrestricted and Gaussian optima (measured here on the grid) plus the particle error."""
    priors = head_on()
    gauss = eds.solve(
        eds.CouplingProblem(priors, collision_probability=P_COLL, radius=RADIUS), method="al"
    )
    assert gauss.converged and gauss.max_violation <= TOL
    init = [sobol_particles(p, 256, seed=i) for i, p in enumerate(priors)]
    t0 = time.perf_counter()
    part = eds.solve(eds.CouplingProblem(priors, init=init, collision_probability=P_COLL,
                                         radius=RADIUS), method="al")
    seconds = time.perf_counter() - t0
    assert part.converged and part.max_violation <= TOL
    bound = P_COLL / (math.pi * (2 * RADIUS) ** 2) * np.ones(priors[0].T)
    grid, gm, gc = grid_optimum_2d(priors, bound)
    pm, pc = _moments(part.preferences)
    qm, qc = _moments(gauss.preferences)
    d_mean = lambda a, b: float(np.abs(a - b).max()) / STD  # noqa: E731
    d_cov = lambda a, b: float(np.abs(a - b).max()) / STD**2  # noqa: E731
    _report(gaussian=gauss.objective, particles=part.objective, grid=grid,
            part_vs_grid=part.objective / grid - 1, grid_vs_gauss=grid / gauss.objective - 1,
            mean_pg=d_mean(pm, gm), cov_pg=d_cov(pc, gc), mean_gq=d_mean(gm, qm),
            cov_gq=d_cov(gc, qc), mean_pq=d_mean(pm, qm), cov_pq=d_cov(pc, qc),
            seconds=seconds)
    # The Gaussian restriction costs: the exact optimum is lower, and the particles find it.
    assert grid < gauss.objective
    assert part.objective == pytest.approx(grid, rel=0.08)
    assert part.objective < gauss.objective
    assert d_mean(pm, gm) <= 0.08 and d_cov(pc, gc) <= 0.12
    # The plan against the Gaussian plan: the structural gap (grid vs Gaussian) is below
    # 0.25 std and 0.3 std^2 here; the particle error adds at most the bounds above.
    assert d_mean(gm, qm) <= 0.25 and d_cov(gc, qc) <= 0.3
    assert d_mean(pm, qm) <= 0.3 and d_cov(pc, qc) <= 0.4
    assert part.objective == pytest.approx(gauss.objective, rel=0.3)


def _three_agents(dtype=F64):
    """The head-on pair two steps on (4 steps) and a third person walking up towards their
    crossing (0.8 m/s from (0, -0.9)): all three pairs exceed their bound at some step."""
    third = eds.GaussianPreference.straight_line(
        torch.tensor([0.0, -0.9]), torch.tensor([0.0, 5.0]), 0.8, 0.2, 4, std=STD, dtype=dtype)
    return [*head_on(T=4, step=2, dtype=dtype), third]


def _check_constraints(problem: eds.CouplingProblem, res: eds.SolveResult, tol=TOL):
    """Re-measure every constraint with the public overlap and wall_mass."""
    prefs = res.preferences
    ratios = []
    for i, j in problem.pairs:
        ratios.append(_np(eds.overlap(prefs[i], prefs[j]) / problem.bound(i, j)))
    walls = []
    if problem.walls is not None:
        walls = [_np(eds.wall_mass(p, problem.walls)) / problem.max_wall_mass for p in prefs]
    if problem.aggregate:
        total = sum(r.sum() for r in ratios) + sum(w.sum() for w in walls)
        assert total / problem.T <= 1 + tol
    else:
        for r in [*ratios, *walls]:
            assert np.all(r <= 1 + tol), r


CASES = {
    "gaussian": dict(),
    "gaussian-walls": dict(walls=True),
    "mean-only": dict(optimize=["mean", "mean"]),
    "mean-only-walls": dict(optimize=["mean", "mean"], walls=True),
    "particles": dict(particles=True),
    "particles-walls": dict(particles=True, walls=True),
    "aggregate": dict(aggregate=True),
    "aggregate-walls": dict(aggregate=True, walls=True),
    "three-agents": dict(three=True),
}


@pytest.mark.parametrize("case", list(CASES))
def test_constraints_met(case):
    """Every returned constraint is met to the default tolerance, re-measured."""
    c = dict(CASES[case])
    priors = _three_agents() if c.pop("three", False) else head_on()
    init = None
    if c.pop("particles", False):
        g = torch.Generator().manual_seed(1)
        init = [eds.ParticlePreference.from_preference(p, 128, generator=g) for p in priors]
    walls = corridor() if c.pop("walls", False) else None
    problem = eds.CouplingProblem(priors, init=init, collision_probability=P_COLL,
                                  radius=RADIUS, walls=walls, **c)
    res = eds.solve(problem, method="al")
    _report(case=case, status=res.status, objective=res.objective,
            max_violation=res.max_violation, iterations=res.iterations,
            evaluations=res.evaluations, seconds=res.seconds)
    assert res.converged and res.status == "converged"
    assert res.max_violation <= TOL
    _check_constraints(problem, res)
    assert math.isfinite(res.objective) and res.objective > 0


def test_infeasible_fixed_particles_raise():
    """Weights cannot bring the overlap below the smallest kernel value of any particle
    pair (here >= N(0.6; 0, 2) = 0.26 with unit bandwidths): the feasibility check says
    so before solving."""
    g = torch.Generator().manual_seed(0)
    p1, p2 = gauss_1d([0.0], [0.1]), gauss_1d([0.05], [0.1])
    init = [eds.ParticlePreference.from_preference(p, 50, generator=g, bandwidth=1.0)
            for p in (p1, p2)]
    with pytest.raises(ValueError, match="infeasible safety bound"):
        eds.solve(eds.CouplingProblem([p1, p2], init=init, max_overlap=0.1), method="al")


def test_infeasible_fixed_gaussians_reported():
    priors = head_on()
    res = eds.solve(eds.CouplingProblem(priors, collision_probability=P_COLL, radius=RADIUS,
                                        free=[False, False]), method="al")
    assert res.status == "infeasible" and not res.converged
    assert res.max_violation > TOL


def test_infeasible_squeezed_by_walls_and_other_agent():
    """1-D: walls beyond +-1 keep the robot inside [-1, 1], where a fixed, wide human's
    density is everywhere above 0.2 (its minimum is N(1; 0, 0.7^2) = 0.207), so no robot
    preference with at most 1 % of its mass in the walls gets the overlap down to 0.1."""
    robot, human = gauss_1d([0.3], [0.3]), gauss_1d([0.0], [0.7])
    walls = eds.Walls(torch.tensor([[[-5.0], [-1.0]], [[1.0], [5.0]]], dtype=F64))
    problem = eds.CouplingProblem([robot, human], max_overlap=0.1, walls=walls,
                                  free=[True, False])
    res = eds.solve(problem, method="al")
    _report(status=res.status, max_violation=res.max_violation, penalty=res.penalty,
            iterations=res.iterations, message=res.message)
    assert res.status == "infeasible" and not res.converged
    assert res.max_violation > TOL


# -- 3. warm start -----------------------------------------------------------------------


def shift_multipliers(lam: torch.Tensor, problem: eds.CouplingProblem, steps: int = 1):
    """Per-step multipliers (pairs x steps, then agents x steps; not ``aggregate``) shifted
    like :func:`~ergodic_dso.shift_preference`: step ``t`` takes step ``t + steps``'s, the
    last one repeated."""
    rows = lam.reshape(-1, problem.T)
    return torch.cat([rows[:, steps:], rows[:, -1:].expand(-1, steps)], 1).flatten()


def test_warm_start_from_shifted_solution():
    """Receding horizon: the next call's priors are one step further along the straight
    lines; its warm start is the last solution shifted by a step, preferences and
    multipliers. Fewer inner iterations and evaluations than a cold start, the same
    optimum.

    The multipliers matter. From the shifted preferences alone (zero multipliers) the
    first inner solve, with no multiplier to hold the constraints, walks away from the warm
    start and the solve costs as much as a cold one (measured: 146 vs 147 inner iterations);
    so it does with the unshifted multipliers that ``warm_start=<SolveResult>`` reuses
    (142). With both shifted: 1."""
    T = 8
    first = eds.solve(eds.CouplingProblem(head_on(T), collision_probability=P_COLL,
                                          radius=RADIUS), method="al")
    assert first.converged
    nxt = eds.CouplingProblem(head_on(T, step=1), collision_probability=P_COLL,
                              radius=RADIUS)
    cold = eds.solve(nxt, method="al")
    shifted = [eds.shift_preference(p) for p in first.preferences]
    warm = eds.solve(nxt, warm_start=shifted,
                     multipliers=shift_multipliers(first.multipliers, nxt), method="al")
    _report(cold_inner=cold.inner_iterations, warm_inner=warm.inner_iterations,
            cold_evals=cold.evaluations, warm_evals=warm.evaluations,
            cold_obj=cold.objective, warm_obj=warm.objective)
    assert cold.converged and warm.converged and warm.max_violation <= TOL
    assert warm.inner_iterations < cold.inner_iterations
    assert warm.evaluations < cold.evaluations
    assert warm.objective == pytest.approx(cold.objective, rel=1e-6)
    for a, b in zip(warm.preferences, cold.preferences, strict=True):
        np.testing.assert_allclose(_np(a.mean()), _np(b.mean()), atol=1e-3)


def test_shift_preference_matches_next_prior():
    """The shifted prior is the next call's prior (straight lines, constant spread)."""
    now, nxt = head_on(8), head_on(8, step=1)
    for a, b in zip(now, nxt, strict=True):
        s = eds.shift_preference(a)
        np.testing.assert_allclose(_np(s.mean()), _np(b.mean()), atol=1e-6)
        np.testing.assert_allclose(_np(s.covariance()), _np(b.covariance()), atol=1e-12)


# -- 4. dtypes, devices, finiteness, ibr, bad input ---------------------------------------


def test_float32_agrees_with_float64():
    """The same head-on problem in both dtypes; results keep the input dtype."""
    res = {}
    for dtype in (torch.float32, F64):
        res[dtype] = eds.solve(eds.CouplingProblem(head_on(dtype=dtype),
                                                   collision_probability=P_COLL,
                                                   radius=RADIUS), method="al")
        assert res[dtype].converged and res[dtype].max_violation <= TOL
        assert all(p.dtype == dtype for p in res[dtype].preferences)
    a, b = res[torch.float32], res[F64]
    _report(f32=a.objective, f64=b.objective, rel=a.objective / b.objective - 1)
    assert a.objective == pytest.approx(b.objective, rel=1e-4)
    for p, q in zip(a.preferences, b.preferences, strict=True):
        np.testing.assert_allclose(_np(p.mean()), _np(q.mean()), atol=1e-4)
        np.testing.assert_allclose(_np(p.covariance()), _np(q.covariance()), atol=1e-4)


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("rep", ["gaussian", "particles"])
def test_results_stay_on_device_and_finite(device, rep):
    """Results live on the input device, and everything the solver returns is finite, also
    for particles that start with zero weights (log-weight -inf)."""
    priors = head_on(device=device)
    init = None
    if rep == "particles":
        g = torch.Generator().manual_seed(2)
        init = [eds.ParticlePreference.from_preference(p, 128, generator=g) for p in priors]
        # Zero weights (log-weight -inf) on a few particles of the robot.
        lw = init[0].log_weights.clone()
        lw[:, :5] = -math.inf
        init[0] = init[0].with_weights(lw)
    problem = eds.CouplingProblem(priors, init=init, collision_probability=P_COLL,
                                  radius=RADIUS)
    res = eds.solve(problem, method="al")
    assert res.converged and res.max_violation <= TOL
    for p in res.preferences:
        assert p.device.type == device
        assert bool(torch.isfinite(p.mean()).all()) and bool(torch.isfinite(p.covariance()).all())
    assert res.multipliers.device.type == device and bool(torch.isfinite(res.multipliers).all())
    assert math.isfinite(res.objective)
    assert all(math.isfinite(h["objective"]) for h in res.history)
    # Gradients at the solution: finite (no NaN from zero weights or the log-overlaps).
    x = problem.variables(res.preferences)
    state = problem.evaluate(x)
    (state.objective + state.constraints.sum()).backward()
    assert all(bool(torch.isfinite(v.grad).all()) for v in x)
    if rep == "particles":
        assert float(res.preferences[0].weights[:, :5].max()) == 0.0


def test_ibr_lowers_overlap_unconstrained():
    """The DistNav-style baseline runs on particles, lowers the overlap where the agents
    meet, and says that it enforced no constraint."""
    priors = head_on()
    g = torch.Generator().manual_seed(3)
    init = [eds.ParticlePreference.from_preference(p, 200, generator=g) for p in priors]
    problem = eds.CouplingProblem(priors, init=init, collision_probability=P_COLL,
                                  radius=RADIUS)
    res = eds.solve(problem, method="ibr")
    assert res.status == "unconstrained" and not res.converged
    before = _np(eds.overlap(*init))
    after = _np(eds.overlap(*res.preferences))
    busy = before > 0.5 * float(problem.bound(0, 1)[0])  # the steps where they interact
    assert busy.any() and np.all(after[busy] < before[busy])
    assert math.isfinite(res.objective)


def _bad(**kw):
    priors = kw.pop("priors", head_on())
    return eds.CouplingProblem(priors, **{"collision_probability": P_COLL, **kw})


@pytest.mark.parametrize("build, match", [
    (lambda: _bad(divergence="hellinger"), "divergence"),
    (lambda: _bad(collision_probability=1.5), "collision_probability"),
    (lambda: _bad(collision_probability=0.0), "collision_probability"),
    (lambda: _bad(max_overlap=0.1), "collision_probability or max_overlap"),
    (lambda: _bad(radius=0.0), "radius"),
    (lambda: _bad(radius=-0.3), "radius"),
    (lambda: _bad(priors=[head_on(6)[0], head_on(5)[1]]), r"priors\[1\]"),
    (lambda: _bad(priors=[eds.GaussianMixturePreference.from_gaussians(head_on()),
                          head_on()[1]]), "init"),
], ids=["divergence", "p>1", "p=0", "both-bounds", "radius0", "radius<0", "mismatched-T",
        "mixture-without-init"])
def test_bad_problem_raises(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_bad_solve_arguments_raise():
    problem = eds.CouplingProblem(head_on(), collision_probability=P_COLL)
    with pytest.raises(ValueError, match="method"):
        eds.solve(problem, method="newton")
    with pytest.raises(ValueError, match="no_such_option"):
        eds.solve(problem, no_such_option=1, method="al")
    with pytest.raises(ValueError, match="tol"):
        eds.solve(problem, method="ibr", tol=1e-3)


# -- 5. divergence variants --------------------------------------------------------------


@pytest.mark.parametrize("divergence", ["ergodic", "wasserstein"])
def test_divergence_variants_solve(divergence):
    priors = head_on(T=3, step=3)  # the three steps around the crossing
    problem = eds.CouplingProblem(priors, collision_probability=P_COLL, radius=RADIUS,
                                  divergence=divergence)
    res = eds.solve(problem, method="al")
    _report(divergence=divergence, objective=res.objective, status=res.status,
            evaluations=res.evaluations)
    assert res.converged and res.max_violation <= TOL
    _check_constraints(problem, res)
    assert res.objective > 0  # the prior itself is infeasible
    assert float(eds.overlap(*priors).max()) > float(problem.bound(0, 1)[0])


# -- the 1-D Figure 4 script -------------------------------------------------------------


def test_figure4_script(tmp_path):
    path = Path(__file__).resolve().parents[2] / "experiments" / "figure4_1d.py"
    spec = importlib.util.spec_from_file_location("figure4_1d", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    t0 = time.perf_counter()
    results = module.main(["--out", str(tmp_path)])
    seconds = time.perf_counter() - t0
    png = tmp_path / "figure4_1d.png"
    assert png.is_file() and png.stat().st_size > 10_000
    tsc, dsc = results["tsc"], results["dsc"]
    _report(tsc=tsc.objective, dsc=dsc.objective, seconds=seconds)
    assert tsc.converged and dsc.converged
    assert tsc.max_violation <= TOL and dsc.max_violation <= TOL
    # DSC has more freedom and TSC's solution is feasible for it.
    assert dsc.objective <= tsc.objective
    # TSC keeps the spreads; DSC narrows them where the agents meet.
    for p, q in zip(tsc.preferences, module.priors(), strict=True):
        np.testing.assert_allclose(_np(p.covariance()), _np(q.covariance()), rtol=1e-12)
    assert any(float((p.flexibility() < 0.9 * q.flexibility()).sum()) > 0
               for p, q in zip(dsc.preferences, module.priors(), strict=True))


def test_ibr_matches_its_update_in_float64():
    """ibr against its update written out in numpy, float64: per step ``log w_i = log wbar_i
    - beta sum_j K_ij w_j / b_ij`` with ``K_ij[n, m] = N(x_n - y_m; 0, (h_i^2 + h_j^2 + rho^2)
    I)``, agents in turn. The library iterates on float32 tables (products to about 1e-7
    relative); measured: log-weights within 3.1e-6 absolute, 1.2e-7 relative (the large
    negative ones, where the cost is large, carry the absolute error)."""
    priors = head_on()
    g = torch.Generator().manual_seed(5)
    init = [eds.ParticlePreference.from_preference(p, 64, generator=g) for p in priors]
    problem = eds.CouplingProblem(priors, init=init, collision_probability=P_COLL,
                                  radius=RADIUS)
    n_iters, beta = 7, 0.8
    res = eds.solve(problem, method="ibr", n_iters=n_iters, beta=beta)
    x = [_np(q.particles) for q in init]  # (T, N, 2)
    h2 = [_np(q.bandwidth) ** 2 for q in init]  # (T,)
    rho2 = 0.0 if problem.collision_width is None else float(problem.collision_width) ** 2
    var = h2[0] + h2[1] + rho2  # (T,)
    sq = ((x[0][:, :, None, :] - x[1][:, None, :, :]) ** 2).sum(-1)  # (T, N, N)
    K = np.exp(-0.5 * sq / var[:, None, None]) / (2 * np.pi * var[:, None, None])
    K = K / _np(problem.bound(0, 1))[:, None, None]
    ref = [_np(problem.references[a].log_weights) for a in range(2)]
    lw = [_np(q.log_weights) for q in init]
    for _ in range(n_iters):
        for a in range(2):
            other = np.exp(lw[1 - a])
            cost = np.einsum("tnm,tm->tn", K, other) if a == 0 else np.einsum(
                "tnm,tn->tm", K, other)
            new = ref[a] - beta * cost
            lw[a] = new - np.log(np.exp(new).sum(-1, keepdims=True))
    for a in range(2):
        np.testing.assert_allclose(_np(res.preferences[a].log_weights), lw[a], rtol=1e-6,
                                   atol=1e-6)


def test_ibr_takes_every_pair_of_an_agent_in_one_product(monkeypatch):
    """Four agents crossing (each in three pairs, some steps far apart and left out): the
    stacked product (each agent's tables stacked along their steps, one gather of the
    others' weights) gives the weights of the pair-by-pair loop it replaces."""
    import ergodic_dso.solvers.ibr as ibr

    T = 6
    starts = [(-1.5, 0.0), (1.5, 0.1), (0.0, -1.5), (0.1, 4.0)]
    goals = [(1.5, 0.0), (-1.5, 0.1), (0.0, 1.5), (0.1, 2.0)]
    priors = [
        eds.GaussianPreference.straight_line(
            torch.tensor(s, dtype=torch.float64), torch.tensor(e, dtype=torch.float64),
            1.0, 0.5, T, std=0.3,
        )
        for s, e in zip(starts, goals, strict=True)
    ]
    g = torch.Generator().manual_seed(3)
    init = [eds.ParticlePreference.from_preference(p, 32, generator=g) for p in priors]
    problem = eds.CouplingProblem(priors, init=init, collision_probability=P_COLL,
                                  radius=RADIUS)
    stacked = eds.solve(problem, method="ibr", n_iters=5)
    monkeypatch.setattr(ibr, "_stacked", lambda left, lw: None)
    looped = eds.solve(problem, method="ibr", n_iters=5)
    for a, b in zip(stacked.preferences, looped.preferences, strict=True):
        torch.testing.assert_close(a.log_weights, b.log_weights, rtol=0, atol=1e-12)
    # the weights moved: the pairs did enter
    assert any(
        float((p.log_weights - q.log_weights).abs().max()) > 1e-3
        for p, q in zip(stacked.preferences, init, strict=True)
    )
