"""Tests for ergodic_dso.distributions: shapes, moments, densities, sampling,
higher-order
statistics, trajectory priors and argument validation.

Tolerances:

* exact identities (moments of particles, law of total covariance, densities against scipy)
  to 1e-10 relative in float64 and 1e-5 in float32 (float32 eps = 1.2e-7 times the few
  dozen operations and condition numbers below ~10 of these small problems);
* numerical integrals of densities to 1e-7 (float64) / 1e-4 (float32): quad and a fine
  tensor grid are accurate to ~1e-10, so this is the density evaluation's own round-off;
* Monte Carlo comparisons to 4.5 standard errors, estimated from the sample itself
  (seeded, so deterministic; 4.5 sigma leaves room for the ~50 comparisons of a grid);
* Mardia's statistics of n Gaussian points: b1 has mean d(d+1)(d+2)/n and b2 has standard
  deviation sqrt(8 d (d+2) / n); the bounds are 5 of those.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats

import ergodic_dso as eds
import kernels
from ergodic_dso.distributions.components import Components, log_cross_kernel

# One intra-op thread: thousands of tiny torch calls here, on a shared two-core machine
# (see the ``single_thread`` fixture).
pytestmark = pytest.mark.usefixtures("single_thread")

DTYPES = [torch.float32, torch.float64]
DIMS = [1, 2, 3]
REPS = ["gaussian", "particles", "mixture"]


def _rtol(dtype):
    return 1e-5 if dtype == torch.float32 else 1e-10


def _np(t):
    return t.detach().double().cpu().numpy()


def _mc_close(sample_stat: np.ndarray, want: np.ndarray, n_sigma: float = 4.5):
    """``sample_stat (n, ...)`` per-draw values; its mean must be within ``n_sigma`` SE."""
    n = sample_stat.shape[0]
    est = sample_stat.mean(0)
    se = sample_stat.std(0) / math.sqrt(n)
    assert np.all(np.abs(est - want) <= n_sigma * se + 1e-12), (est, want, se)


def _mc_close_weighted(values: np.ndarray, w: np.ndarray, want: np.ndarray, n_sigma=4.5):
    """Weighted mean of ``values (n, ...)`` with weights ``w (n,)`` (summing to 1) within
    ``n_sigma`` standard errors ``sqrt(sum w^2 (v - est)^2)`` of ``want``."""
    wb = w.reshape(-1, *([1] * (values.ndim - 1)))
    est = (wb * values).sum(0)
    se = np.sqrt((wb**2 * (values - est) ** 2).sum(0))
    assert np.all(np.abs(est - want) <= n_sigma * se + 1e-12), (est, want, se)


def _np_density(p, t: int, x: np.ndarray) -> np.ndarray:
    """Reference density of step ``t`` at points ``x (M, d)``, written out with scipy."""
    if isinstance(p, eds.GaussianPreference):
        return stats.multivariate_normal(_np(p.mean()[t]), _np(p.covariance()[t])).pdf(x)
    if isinstance(p, eds.ParticlePreference):
        h2 = float(p.bandwidth[t]) ** 2
        out = np.zeros(len(x))
        for xn, wn in zip(_np(p.particles[t]), _np(p.weights[t]), strict=True):
            out += wn * stats.multivariate_normal(xn, h2 * np.eye(p.d)).pdf(x)
        return out
    c = p.components()
    out = np.zeros(len(x))
    for k in range(p.K):
        mvn = stats.multivariate_normal(_np(c.means[t, k]), _np(c.cov[t, k]))
        out += math.exp(float(c.log_weights[t, k])) * mvn.pdf(x)
    return out


# -- shapes -------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("rep", REPS)
def test_shapes(rep, d, dtype, make_pref):
    T, N, K = 3, 11, 2
    p = make_pref(rep, d, dtype, T=T, N=N, K=K)
    assert (p.T, p.d, p.dtype, p.device) == (T, d, dtype, torch.device("cpu"))
    assert p.mean().shape == (T, d)
    assert p.covariance().shape == (T, d, d)
    assert p.flexibility().shape == (T,)
    assert eds.flexibility(p).shape == (T,)
    if rep != "mixture":  # a mixture's Mardia statistics use 4096 draws: tested below
        assert p.skewness().shape == (T,) and p.kurtosis().shape == (T,)
    g = torch.Generator().manual_seed(0)
    assert p.sample(5, generator=g).shape == (T, 5, d)
    assert p.log_prob(torch.zeros(T, 4, d, dtype=dtype)).shape == (T, 4)
    for out in (p.mean(), p.covariance(), p.flexibility(), p.kurtosis()):
        assert out.dtype == dtype
    c = p.components()
    assert c.means.shape[0] == T and c.means.shape[-1] == d
    assert c.log_weights.shape == c.means.shape[:2]
    if rep == "particles":
        assert p.particles.shape == (T, N, d)
        assert p.log_weights.shape == (T, N) and p.weights.shape == (T, N)
        assert p.bandwidth.shape == (T,)
        assert p.N == N and p.effective_sample_size().shape == (T,)
    if rep == "mixture":
        assert p.K == K
    if rep == "gaussian":
        assert p.cholesky.shape == (T, d, d)
    assert p.detach().mean().shape == (T, d)
    assert "T=3" in repr(p)


# -- moments ------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", DIMS)
def test_particle_moments_are_weighted_moments_plus_bandwidth(d, dtype, make_pref):
    p = make_pref("particles", d, dtype, T=3, N=25, bandwidth=0.37)
    x, w, h = _np(p.particles), _np(p.weights), _np(p.bandwidth)
    for t in range(p.T):
        mu = (w[t, :, None] * x[t]).sum(0)
        c = x[t] - mu
        cov = np.einsum("n,ni,nj->ij", w[t], c, c) + h[t] ** 2 * np.eye(d)
        np.testing.assert_allclose(_np(p.mean()[t]), mu, rtol=_rtol(dtype), atol=1e-6)
        np.testing.assert_allclose(_np(p.covariance()[t]), cov, rtol=_rtol(dtype), atol=1e-6)
        assert float(p.flexibility()[t]) == pytest.approx(np.trace(cov), rel=_rtol(dtype))
    assert np.allclose(w.sum(-1), 1.0, rtol=1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", DIMS)
def test_mixture_moments_law_of_total_covariance(d, dtype, make_pref):
    p = make_pref("mixture", d, dtype, T=2, K=3)
    c = p.components()
    for t in range(p.T):
        w = np.exp(_np(c.log_weights[t]))
        m, C = _np(c.means[t]), _np(c.cov[t])
        mu = w @ m
        cov = sum(w[k] * C[k] for k in range(3)) + sum(
            w[k] * np.outer(m[k] - mu, m[k] - mu) for k in range(3)
        )
        np.testing.assert_allclose(_np(p.mean()[t]), mu, rtol=_rtol(dtype), atol=1e-6)
        np.testing.assert_allclose(_np(p.covariance()[t]), cov, rtol=_rtol(dtype), atol=1e-6)
        assert float(p.flexibility()[t]) == pytest.approx(np.trace(cov), rel=_rtol(dtype))


@pytest.mark.parametrize("d", [1, 2])
def test_mixture_moments_monte_carlo(d, make_pref):
    """Mean and covariance of the mixture against 200000 seeded draws (4.5 SE)."""
    p = make_pref("mixture", d, torch.float64, T=2, K=3)
    x = _np(p.sample(200_000, generator=torch.Generator().manual_seed(7)))
    for t in range(p.T):
        mu = _np(p.mean()[t])
        _mc_close(x[t], mu)
        c = x[t] - mu
        prods = np.einsum("ni,nj->nij", c, c)
        _mc_close(prods, _np(p.covariance()[t]))


def test_gaussian_flexibility_is_trace():
    cov = torch.tensor([[[0.5, 0.1], [0.1, 0.2]], [[1.0, 0.0], [0.0, 3.0]]], dtype=torch.float64)
    p = eds.GaussianPreference(torch.zeros(2, 2, dtype=torch.float64), cov)
    assert torch.allclose(p.flexibility(), torch.tensor([0.7, 4.0], dtype=torch.float64))
    assert torch.allclose(eds.flexibility(p), p.flexibility())
    assert torch.allclose(p.cholesky @ p.cholesky.mT, cov)


def test_moment_matched_mixture(make_pref):
    p = make_pref("mixture", 2, torch.float64)
    g = p.moment_matched()
    assert isinstance(g, eds.GaussianPreference)
    assert torch.allclose(g.mean(), p.mean()) and torch.allclose(g.covariance(), p.covariance())


def test_mixture_from_gaussians(make_pref):
    a = make_pref("gaussian", 2, torch.float64, seed=1)
    b = make_pref("gaussian", 2, torch.float64, seed=2)
    m = eds.GaussianMixturePreference.from_gaussians([a, b], [1.0, 3.0])
    assert m.K == 2
    w = m.components().log_weights.exp()
    assert torch.allclose(w, torch.tensor([[0.25, 0.75]] * 2, dtype=torch.float64))
    x = torch.randn(2, 5, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    want = torch.log(0.25 * a.prob(x) + 0.75 * b.prob(x))
    assert torch.allclose(m.log_prob(x), want, rtol=1e-12)
    with pytest.raises(ValueError, match="gaussians"):
        eds.GaussianMixturePreference.from_gaussians([])
    with pytest.raises(ValueError, match="weights"):
        eds.GaussianMixturePreference.from_gaussians([a, b], [1.0, -1.0])
    with pytest.raises(ValueError, match="weights"):
        eds.GaussianMixturePreference.from_gaussians([a, b], [1.0, 1.0, 1.0])


# -- densities ----------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("rep", REPS)
def test_log_prob_matches_scipy(rep, d, dtype, make_pref):
    p = make_pref(rep, d, dtype, T=2, N=12)
    x = torch.randn(2, 9, d, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    got = p.log_prob(x.to(dtype))
    for t in range(2):
        want = np.log(_np_density(p, t, _np(x[t])))
        np.testing.assert_allclose(_np(got[t]), want, rtol=_rtol(dtype), atol=1e-5)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("rep", REPS)
def test_log_prob_integrates_to_one_1d(rep, dtype, make_pref):
    p = make_pref(rep, 1, dtype, T=2, N=15)
    tol = 1e-4 if dtype == torch.float32 else 1e-7
    for t in range(p.T):

        def f(x, t=t):
            pts = torch.full((p.T, 1, 1), x, dtype=dtype)
            return float(p.prob(pts)[t, 0])

        eps = 1e-6 if dtype == torch.float32 else 1e-10
        val, _ = integrate.quad(f, -15, 15, epsabs=eps, epsrel=eps, limit=200)
        assert val == pytest.approx(1.0, abs=tol)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("rep", REPS)
def test_log_prob_integrates_to_one_2d(rep, dtype, make_pref, grid_points):
    p = make_pref(rep, 2, dtype, T=2, N=15)
    pts, vol = grid_points(-7.0, 7.0, 201, 2, p.T, dtype)
    tot = p.prob(pts).double().sum(-1) * vol
    tol = 1e-4 if dtype == torch.float32 else 1e-7
    np.testing.assert_allclose(tot.numpy(), 1.0, atol=tol)


def test_log_prob_accepts_flat_points_in_1d(make_pref):
    p = make_pref("mixture", 1, torch.float64, T=2)
    x = torch.linspace(-1, 1, 5, dtype=torch.float64).expand(2, 5)
    assert torch.equal(p.log_prob(x), p.log_prob(x.unsqueeze(-1)))
    with pytest.raises(ValueError, match="x"):
        p.log_prob(torch.zeros(3, 5, 1))


def test_log_cross_kernel_matches_pairwise_formula(make_pref):
    a = make_pref("particles", 2, torch.float64, N=5).components()
    b = make_pref("mixture", 2, torch.float64, K=3).components()
    lk = log_cross_kernel(a, b, extra_var=torch.tensor([0.1, 0.2], dtype=torch.float64))
    assert lk.shape == (2, 5, 3)
    for t in range(2):
        for k in range(5):
            for j in range(3):
                cov = _np(a.full_cov()[t, 0] + b.cov[t, j]) + [0.1, 0.2][t] * np.eye(2)
                want = stats.multivariate_normal(_np(b.means[t, j]), cov).logpdf(_np(a.means[t, k]))
                assert float(lk[t, k, j]) == pytest.approx(want, rel=1e-10)
    iso = Components(a.means, a.log_weights, torch.full((2, 1), 0.3, dtype=torch.float64), "iso")
    assert iso.full_cov().shape == (2, 1, 2, 2)


# -- sampling -----------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", [1, 2])
@pytest.mark.parametrize("rep", REPS)
def test_sample_reproducible_and_moments(rep, d, dtype, make_pref):
    p = make_pref(rep, d, dtype, T=2, N=20)
    a = p.sample(100_000, generator=torch.Generator().manual_seed(3))
    b = p.sample(100_000, generator=torch.Generator().manual_seed(3))
    c = p.sample(100, generator=torch.Generator().manual_seed(4))
    assert a.dtype == dtype and torch.equal(a, b)
    assert not torch.equal(a[:, :100], c)
    x = _np(a)
    for t in range(p.T):
        mu = _np(p.mean()[t])
        _mc_close(x[t], mu)
        cen = x[t] - mu
        _mc_close(np.einsum("ni,nj->nij", cen, cen), _np(p.covariance()[t]))


def test_sample_rejects_bad_n(make_pref):
    with pytest.raises(ValueError, match="n must be"):
        make_pref("gaussian", 2).sample(0)


# -- Mardia's skewness and kurtosis -------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", DIMS)
def test_mardia_gaussian_particles(d, dtype):
    n = 3000
    g = torch.Generator().manual_seed(11)
    A = torch.randn(d, d, generator=g, dtype=torch.float64) + 2 * torch.eye(d)
    x = torch.randn(2, n, d, generator=g, dtype=torch.float64) @ A.T + 3.0
    p = eds.ParticlePreference(x.to(dtype), bandwidth=0.1)
    b1, b2 = _np(p.skewness()), _np(p.kurtosis())
    assert np.all(b1 >= 0) and np.all(b1 < 5 * d * (d + 1) * (d + 2) / n)
    assert np.all(np.abs(b2 - d * (d + 2)) < 5 * math.sqrt(8 * d * (d + 2) / n))


@pytest.mark.parametrize("d", DIMS)
def test_mardia_closed_form_for_gaussian(d, make_pref):
    p = make_pref("gaussian", d)
    assert torch.equal(p.skewness(), torch.zeros(p.T, dtype=p.dtype))
    assert torch.equal(p.kurtosis(), torch.full((p.T,), float(d * (d + 2)), dtype=p.dtype))


@pytest.mark.parametrize("d", DIMS)
def test_mardia_single_component_mixture_is_gaussian(d):
    """The default estimate uses 4096 seeded draws, so the bounds are those of n = 4096."""
    g = torch.Generator().manual_seed(2)
    m = torch.randn(1, 1, d, generator=g, dtype=torch.float64)
    cov = (0.5 * torch.eye(d, dtype=torch.float64)).expand(1, 1, d, d)
    p = eds.GaussianMixturePreference(m, cov)
    n = 4096
    assert float(p.skewness()[0]) < 5 * d * (d + 1) * (d + 2) / n
    assert abs(float(p.kurtosis()[0]) - d * (d + 2)) < 5 * math.sqrt(8 * d * (d + 2) / n)


@pytest.mark.parametrize("d", DIMS)
def test_mardia_skewed_sample(d):
    """Independent exponential coordinates: b1 = sum of squared skewnesses = 4 d, b2 large."""
    g = torch.Generator().manual_seed(9)
    x = -torch.log(torch.rand(1, 3000, d, generator=g, dtype=torch.float64))
    p = eds.ParticlePreference(x, bandwidth=0.1)
    assert float(p.skewness()[0]) > 2.0 * d  # population value 4 d
    assert float(p.kurtosis()[0]) > d * (d + 2) + 3.0
    # A skewed, asymmetric two-component mixture is skewed too.
    means = torch.tensor([[[0.0] * d, [3.0] * d]], dtype=torch.float64)
    covs = (0.3 * torch.eye(d, dtype=torch.float64)).expand(1, 2, d, d)
    mix = eds.GaussianMixturePreference(means, covs, torch.log(torch.tensor([0.85, 0.15])))
    assert float(mix.skewness()[0]) > 0.5


def test_mardia_weighted_particles_equal_repeated_particles():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 7, 2, generator=g, dtype=torch.float64)
    counts = torch.tensor([1, 2, 3, 1, 1, 4, 2])
    rep = eds.ParticlePreference(torch.repeat_interleave(x, counts, 1), bandwidth=0.1)
    wtd = eds.ParticlePreference(x, torch.log(counts.double() / counts.sum())[None], 0.1)
    assert torch.allclose(rep.skewness(), wtd.skewness(), rtol=1e-10)
    assert torch.allclose(rep.kurtosis(), wtd.kurtosis(), rtol=1e-10)


# -- trajectory priors --------------------------------------------------------------------


@pytest.mark.parametrize("d", [1, 2])
@pytest.mark.parametrize("prior_kind", ["gaussian", "mixture"])
def test_from_preference_marginals_match_prior(prior_kind, d, make_pref):
    prior = make_pref(prior_kind, d, torch.float64, T=4, K=2)
    n = 40_000
    p = eds.ParticlePreference.from_preference(
        prior, n, generator=torch.Generator().manual_seed(1), lengthscale=0.6, dt=0.2
    )
    assert p.particles.shape == (4, n, d) and p.N == n
    if prior_kind == "gaussian":
        assert torch.allclose(p.weights, torch.full((4, n), 1.0 / n, dtype=torch.float64))
    else:  # the fixture's mixture weights change over time: importance weights
        assert not torch.allclose(p.weights[0], p.weights[1])
    want_h = 0.1 * torch.sqrt(prior.flexibility() / d)
    assert torch.allclose(p.bandwidth, want_h)
    x, w = _np(p.particles), _np(p.weights)
    for t in range(4):
        mu = _np(prior.mean()[t])
        _mc_close_weighted(x[t], w[t], mu)
        cen = x[t] - mu
        _mc_close_weighted(np.einsum("ni,nj->nij", cen, cen), w[t], _np(prior.covariance()[t]))
    # The surrogate's covariance is the weighted point set's plus h^2 I.
    xt, wt = p.particles[1], p.weights[1]
    c = xt - (wt[:, None] * xt).sum(0)
    point_cov = torch.einsum("n,ni,nj->ij", wt, c, c)
    assert torch.allclose(
        p.covariance()[1], point_cov + want_h[1] ** 2 * torch.eye(d, dtype=torch.float64)
    )


def test_from_preference_constant_mixture_weights_give_uniform_weights():
    means = torch.tensor([[-1.0, 0.0], [1.0, 0.5]], dtype=torch.float64).expand(3, 2, 2)
    covs = (0.2 * torch.eye(2, dtype=torch.float64)).expand(3, 2, 2, 2)
    prior = eds.GaussianMixturePreference(means, covs, torch.log(torch.tensor([0.3, 0.7])))
    p = eds.ParticlePreference.from_preference(prior, 100, torch.Generator().manual_seed(0))
    assert torch.allclose(p.weights, torch.full((3, 100), 0.01, dtype=torch.float64))


def test_from_preference_keeps_each_particle_on_one_mode():
    means = torch.tensor([[-3.0], [3.0]], dtype=torch.float64).expand(5, 2, 1)
    covs = torch.full((5, 2, 1, 1), 0.1, dtype=torch.float64)
    prior = eds.GaussianMixturePreference(means, covs, torch.log(torch.tensor([0.3, 0.7])))
    p = eds.ParticlePreference.from_preference(
        prior, 4000, generator=torch.Generator().manual_seed(0), lengthscale=None
    )
    side = torch.sign(p.particles[..., 0])
    assert torch.all(side == side[0])
    assert float((side[0] > 0).double().mean()) == pytest.approx(
        0.7, abs=4.5 * (0.21 / 4000) ** 0.5
    )


@pytest.mark.parametrize("kernel", ["se", "matern52"])
def test_from_preference_trajectories_are_temporally_correlated(kernel):
    T, dt, ell, n = 6, 0.2, 0.5, 20_000
    prior = eds.GaussianPreference.straight_line(
        torch.zeros(2), torch.tensor([5.0, 0.0]), 1.0, dt, T, std=0.4, dtype=torch.float64
    )
    g = torch.Generator().manual_seed(2)
    p = eds.ParticlePreference.from_preference(prior, n, g, lengthscale=ell, dt=dt, kernel=kernel)
    z = (p.particles - prior.mean()[:, None]) / 0.4  # unit-variance noise, (T, n, 2)
    t = torch.arange(1, T + 1, dtype=torch.float64) * dt
    want = kernels.TEMPORAL_KERNELS[kernel](t, t, lengthscale=ell)
    for k in range(2):
        emp = torch.corrcoef(z[..., k])
        # Correlation estimates have SE (1 - rho^2) / sqrt(n) <= 0.007.
        assert (emp - want).abs().max() < 0.03
    assert float(torch.corrcoef(z[..., 0])[0, 1]) > 0.8
    indep = eds.ParticlePreference.from_preference(prior, n, g, lengthscale=None)
    zi = (indep.particles - prior.mean()[:, None]) / 0.4
    off = torch.corrcoef(zi[..., 0]) - torch.eye(T, dtype=torch.float64)
    assert off.abs().max() < 0.03


def test_from_preference_bandwidth_options(make_pref):
    prior = make_pref("gaussian", 2)
    g = torch.Generator().manual_seed(0)
    p = eds.ParticlePreference.from_preference(prior, 500, g, bandwidth=0.05)
    assert torch.allclose(p.bandwidth, torch.full((2,), 0.05, dtype=torch.float64))
    s = eds.ParticlePreference.from_preference(prior, 500, g, bandwidth="scott")
    assert torch.allclose(s.bandwidth, kernels.scott(s.particles))
    same = eds.ParticlePreference.from_preference(
        prior, 50, torch.Generator().manual_seed(5)
    ).particles
    again = eds.ParticlePreference.from_preference(
        prior, 50, torch.Generator().manual_seed(5)
    ).particles
    assert torch.equal(same, again)
    with pytest.raises(ValueError, match="prior"):
        eds.ParticlePreference.from_preference(make_pref("particles", 2), 10)


@pytest.mark.parametrize("kernel", ["se", "matern52"])
def test_gaussian_process_noise(kernel):
    z = eds.gaussian_process_noise(
        5, 30_000, 2, 0.2, 0.4, kernel, torch.Generator().manual_seed(0), torch.float32
    )
    assert z.shape == (5, 30_000, 2) and z.dtype == torch.float32
    var = z.double().var(1)
    assert (var - 1.0).abs().max() < 5 * math.sqrt(2 / 30_000)
    with pytest.raises(ValueError, match="kernel"):
        eds.gaussian_process_noise(5, 3, 2, 0.2, 0.4, "rbf")


@pytest.mark.parametrize("kernel", ["se", "matern52"])
def test_anchored_noise_is_the_process_conditioned_on_zero_now(kernel):
    """``anchored=True``: the covariance of the samples is ``k(t_i, t_j) - k(t_i, 0) k(0,
    t_j)`` on ``t = dt .. T dt`` (the kernel's process conditioned on ``z(0) = 0``), checked
    entry by entry against the sample covariance of 40 000 sequences (within 5 standard
    errors of each entry)."""
    T, n, dt, ell = 6, 40_000, 0.2, 0.8
    z = eds.gaussian_process_noise(
        T, n, 1, dt, ell, kernel, torch.Generator().manual_seed(3), anchored=True
    )[..., 0].double()  # (T, n)
    t = torch.arange(1, T + 1, dtype=F64) * dt
    k = kernels.TEMPORAL_KERNELS[kernel]
    kt = k(t, t, lengthscale=ell)
    k0 = k(t, torch.zeros(1, dtype=F64), lengthscale=ell)
    want = kt - k0 @ k0.T
    got = z @ z.T / n
    # standard error of a sample covariance of Gaussians: sqrt((S_ii S_jj + S_ij^2) / n)
    se = torch.sqrt((want.diag()[:, None] * want.diag()[None, :] + want**2) / n)
    assert bool(((got - want).abs() <= 5 * se + 1e-12).all())
    # the spread grows from near zero at the first step
    assert float(want[0, 0]) < 0.1 and float(want[-1, -1]) > 0.5
    with pytest.raises(ValueError, match="lengthscale"):
        eds.gaussian_process_noise(5, 3, 2, 0.2, None, anchored=True)


def test_anchored_trajectories_start_at_the_prior_start():
    """Anchored trajectory samples of a straight-line prior: the first step's spread is the
    prior's times ``sqrt(1 - k(dt, 0)^2)``, and the sample mean is the prior's intent at every
    step (up to sampling error)."""
    prior = eds.GaussianPreference.straight_line(
        torch.zeros(2, dtype=F64), torch.tensor([10.0, 0.0], dtype=F64), 1.0, 0.2, 15,
        std=0.3,
    )
    n = 20_000
    p = eds.ParticlePreference.from_preference(
        prior, n, torch.Generator().manual_seed(1), lengthscale=1.0, anchored=True
    )
    x = p.particles  # (T, n, 2)
    std0 = float(x[0].std(0).mean())
    want0 = 0.3 * math.sqrt(1 - math.exp(-(0.2**2)))  # the SE kernel at 0.2 s, 1 s scale
    assert std0 == pytest.approx(want0, rel=0.03)
    spread = torch.sqrt(prior.flexibility() / 2)  # (T,) per-axis std
    err = (x.mean(1) - prior.mean()).norm(dim=-1)
    assert bool((err <= 5 * spread / math.sqrt(n)).all())


def _same_particles(p, q):
    return (torch.equal(p.particles, q.particles) and torch.equal(p.log_weights, q.log_weights)
            and torch.equal(p.bandwidth, q.bandwidth))  # fmt: skip


@pytest.mark.parametrize("anchored", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_trajectory_sampler_is_from_preference_with_its_seed(dtype, anchored):
    """A sampler's samples are ``from_preference``'s from a generator with its seed, to the
    bit, call after call: Gaussian priors that move and change spread between calls (whose
    draws it keeps: the second and third calls reuse the first call's noise), a mixture
    whose weights change over time (drawn at every call), a fixed bandwidth and priors of
    another horizon (drawn and kept apart)."""
    sampler = eds.TrajectorySampler(40, 7, lengthscale=0.8, dt=0.25, anchored=anchored)

    def line(x0, std, T=6):
        return eds.GaussianPreference.straight_line(
            torch.tensor([x0, 0.0], dtype=dtype), torch.tensor([5.0, 1.0], dtype=dtype), 1.2,
            0.25, T, std=std,
        )

    def want(prior, bandwidth="prior"):
        return eds.ParticlePreference.from_preference(
            prior, 40, torch.Generator().manual_seed(7), bandwidth=bandwidth,
            lengthscale=0.8, dt=0.25, anchored=anchored,
        )

    for prior in (line(0.0, 0.3), line(0.4, 0.5), line(-1.0, 0.2), line(0.0, 0.3, T=9)):
        assert _same_particles(sampler.sample(prior), want(prior))
    assert _same_particles(sampler.sample(line(0.2, 0.3), 0.05), want(line(0.2, 0.3), 0.05))
    assert len(sampler._kept) == 2  # one per horizon
    assert sampler.draws(line(3.0, 0.1)).z is sampler.draws(line(0.0, 0.3)).z  # kept
    means = torch.tensor([[-1.0, 0.0], [1.0, 0.5]], dtype=dtype).expand(6, 2, 2)
    covs = (0.2 * torch.eye(2, dtype=dtype)).expand(6, 2, 2, 2)
    lw = torch.log(torch.linspace(0.2, 0.8, 6, dtype=dtype))
    mix = eds.GaussianMixturePreference(
        means, covs, torch.stack([lw, torch.log1p(-lw.exp())], -1)
    )
    got = sampler.sample(mix)
    assert _same_particles(got, want(mix))
    assert not bool((got.log_weights == got.log_weights[0, 0]).all())  # importance weights
    assert len(sampler._kept) == 2  # a mixture's draws are not kept


def test_trajectory_sampler_refuses_bad_input():
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        eds.TrajectorySampler(0, 1)
    with pytest.raises(TypeError, match="seed must be an integer"):
        eds.TrajectorySampler(10, 1.5)
    parts = eds.ParticlePreference(torch.zeros(2, 3, 2, dtype=torch.float64), None, 0.1)
    with pytest.raises(ValueError, match="prior must be Gaussian"):
        eds.TrajectorySampler(10, 1).sample(parts)


# -- straight-line intent -----------------------------------------------------------------


@pytest.mark.parametrize("d", DIMS)
def test_straight_line_intent_stops_at_goal(d):
    start = torch.zeros(d, dtype=torch.float64)
    u = torch.ones(d, dtype=torch.float64) / math.sqrt(d)
    goal = start + 1.0 * u
    x = eds.straight_line_intent(start, goal, speed=1.0, dt=0.3, T=6)
    assert x.shape == (6, d)
    dist = torch.tensor([0.3, 0.6, 0.9, 1.0, 1.0, 1.0], dtype=torch.float64)
    assert torch.allclose(x, dist[:, None] * u, atol=1e-12)


def test_straight_line_intent_values_and_checks():
    x = eds.straight_line_intent(torch.tensor([-5.0, 0.0]), torch.tensor([5.0, 0.0]), 1.2, 0.2, 3)
    assert torch.allclose(x, torch.tensor([[-4.76, 0.0], [-4.52, 0.0], [-4.28, 0.0]]))
    same = eds.straight_line_intent(torch.tensor([1.0, 2.0]), torch.tensor([1.0, 2.0]), 1.0, 0.2, 4)
    assert torch.allclose(same, torch.tensor([1.0, 2.0]).expand(4, 2))
    for kwargs, name in [
        ({"speed": 0.0}, "speed"),
        ({"dt": -1.0}, "dt"),
        ({"T": 0}, "T"),
    ]:
        args = {"start": torch.zeros(2), "goal": torch.ones(2), "speed": 1.0, "dt": 0.2, "T": 3}
        args.update(kwargs)
        with pytest.raises(ValueError, match=name):
            eds.straight_line_intent(**args)
    with pytest.raises(ValueError, match="goal"):
        eds.straight_line_intent(torch.zeros(2), torch.ones(3), 1.0, 0.2, 3)
    with pytest.raises(ValueError, match="start"):
        eds.straight_line_intent(torch.zeros(2, 2), torch.ones(2), 1.0, 0.2, 3)
    with pytest.raises(ValueError, match="start"):
        eds.straight_line_intent(torch.tensor([math.nan, 0.0]), torch.ones(2), 1.0, 0.2, 3)


def test_gaussian_straight_line_prior():
    p = eds.GaussianPreference.straight_line(
        torch.zeros(2),
        torch.tensor([3.0, 4.0]),
        1.0,
        0.5,
        12,
        std=0.3,
        diffusion=0.2,
        dtype=torch.float64,
    )
    assert torch.allclose(p.mean()[-1], torch.tensor([3.0, 4.0], dtype=torch.float64))
    assert torch.allclose(p.mean()[0], torch.tensor([0.3, 0.4], dtype=torch.float64))
    t = torch.arange(1, 13, dtype=torch.float64) * 0.5
    assert torch.allclose(p.flexibility(), 2 * (0.09 + 0.2 * t))
    with pytest.raises(ValueError, match="std"):
        eds.GaussianPreference.straight_line(torch.zeros(2), torch.ones(2), 1.0, 0.2, 3, std=0.0)
    with pytest.raises(ValueError, match="diffusion"):
        eds.GaussianPreference.straight_line(
            torch.zeros(2), torch.ones(2), 1.0, 0.2, 3, diffusion=-1.0
        )


# -- validation ---------------------------------------------------------------------------

F64 = torch.float64


def _eye(T, d):
    return torch.eye(d, dtype=F64).expand(T, d, d).clone()


@pytest.mark.parametrize(
    "mean, cov, name",
    [
        (torch.zeros(3, dtype=F64), _eye(3, 2), "mean"),  # mean not (T, d)
        (torch.zeros(2, 3, 2, dtype=F64), _eye(2, 2), "mean"),
        (torch.zeros(3, 2, dtype=F64), _eye(2, 2), "cov"),  # wrong T
        (torch.zeros(3, 2, dtype=F64), _eye(3, 3), "cov"),  # wrong d
        (torch.zeros(3, 2, dtype=F64), torch.ones(3, 2, dtype=F64), "cov"),
        (torch.tensor([[0.0, math.nan]], dtype=F64), _eye(1, 2), "mean"),
        (torch.tensor([[0.0, math.inf]], dtype=F64), _eye(1, 2), "mean"),
        (torch.zeros(1, 2, dtype=F64), torch.tensor([[[1.0, 0.5], [0.0, 1.0]]], dtype=F64), "cov"),
        (torch.zeros(1, 2, dtype=F64), torch.tensor([[[1.0, 2.0], [2.0, 1.0]]], dtype=F64), "cov"),
        (torch.zeros(1, 2, dtype=F64), torch.tensor([[[1.0, 0.0], [0.0, 0.0]]], dtype=F64), "cov"),
        (torch.zeros(1, 2, dtype=F64), torch.tensor([[[1.0, 0.0], [0.0, math.nan]]]), "cov"),
    ],
)
def test_gaussian_validation(mean, cov, name):
    with pytest.raises(ValueError, match=name):
        eds.GaussianPreference(mean, cov)


def test_gaussian_validation_messages():
    with pytest.raises(ValueError, match="cov must be symmetric"):
        eds.GaussianPreference(torch.zeros(1, 2), torch.tensor([[[1.0, 0.5], [0.0, 1.0]]]))
    with pytest.raises(ValueError, match="cov must be positive definite"):
        eds.GaussianPreference(torch.zeros(1, 2), torch.tensor([[[1.0, 2.0], [2.0, 1.0]]]))
    # Symmetry is judged relative to the matrix's scale, so round-off passes.
    c = torch.tensor([[[1.0, 0.3], [0.3 + 1e-9, 1.0]]], dtype=F64)
    with pytest.raises(ValueError, match="symmetric"):
        eds.GaussianPreference(torch.zeros(1, 2, dtype=F64), c)
    c = torch.tensor([[[1.0, 0.3], [0.3 + 1e-15, 1.0]]], dtype=F64)
    eds.GaussianPreference(torch.zeros(1, 2, dtype=F64), c)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"particles": torch.zeros(4, 2)}, "particles"),
        ({"particles": torch.zeros(1, 2, 4, 2)}, "particles"),
        ({"particles": torch.tensor([[[0.0], [math.nan]]])}, "particles"),
        ({"particles": torch.tensor([[[0.0], [math.inf]]])}, "particles"),
        ({"log_weights": torch.zeros(2, 3)}, "log_weights"),
        ({"log_weights": torch.zeros(2)}, "log_weights"),
        ({"log_weights": torch.tensor([[0.0, math.nan]]).expand(2, 2)}, "log_weights"),
        ({"log_weights": torch.tensor([[0.0, math.inf]]).expand(2, 2)}, "log_weights"),
        ({"log_weights": torch.full((2, 2), -math.inf)}, "log_weights"),
        ({"log_weights": torch.zeros(2, 2)}, "log_weights"),  # sums to 2
        ({"bandwidth": 0.0}, "bandwidth"),
        ({"bandwidth": -0.1}, "bandwidth"),
        ({"bandwidth": torch.tensor([0.1, -0.1])}, "bandwidth"),
        ({"bandwidth": torch.tensor([0.1, 0.1, 0.1])}, "bandwidth"),
        ({"bandwidth": math.nan}, "bandwidth"),
        ({"bandwidth": "prior"}, "bandwidth"),
        ({"bandwidth": "sheather-jones"}, "bandwidth"),
    ],
)
def test_particle_validation(kwargs, name):
    args = {"particles": torch.randn(2, 2, 1, generator=torch.Generator().manual_seed(0))}
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        eds.ParticlePreference(**args)


def test_particle_log_weights_normalize():
    x = torch.randn(2, 3, 2, generator=torch.Generator().manual_seed(0), dtype=F64)
    raw = torch.tensor([[1.0, 2.0, 3.0], [0.0, -math.inf, 5.0]], dtype=F64)
    with pytest.raises(ValueError, match="normalize=True"):
        eds.ParticlePreference(x, raw, 0.2)
    p = eds.ParticlePreference(x, raw, 0.2, normalize=True)
    assert torch.allclose(p.weights.sum(-1), torch.ones(2, dtype=F64))
    assert torch.allclose(p.weights, torch.softmax(raw, -1))
    assert float(p.weights[1, 1]) == 0.0
    q = p.with_weights(raw)
    assert torch.allclose(q.weights, p.weights) and torch.equal(q.bandwidth, p.bandwidth)
    # Float32 log-weights that normalise to float32 precision are accepted.
    lw32 = torch.log(torch.tensor([[0.2, 0.3, 0.5]] * 2))
    eds.ParticlePreference(x.float(), lw32, 0.2)


def test_particle_bandwidth_forms():
    x = torch.randn(3, 40, 2, generator=torch.Generator().manual_seed(0), dtype=F64)
    assert torch.allclose(eds.ParticlePreference(x).bandwidth, kernels.scott(x))
    assert torch.allclose(
        eds.ParticlePreference(x, bandwidth="silverman").bandwidth, kernels.silverman(x)
    )
    per_step = torch.tensor([0.1, 0.2, 0.3], dtype=F64)
    assert torch.equal(eds.ParticlePreference(x, bandwidth=per_step).bandwidth, per_step)
    assert torch.allclose(
        eds.ParticlePreference(x, bandwidth=0.25).bandwidth, torch.full((3,), 0.25, dtype=F64)
    )
    same = torch.zeros(1, 5, 2, dtype=F64)  # degenerate: all particles on one point
    assert float(eds.ParticlePreference(same).bandwidth[0]) > 0


@pytest.mark.parametrize(
    "means, covs, lw, name",
    [
        (torch.zeros(2, 3), _eye(2, 3), None, "means"),
        (torch.zeros(2, 2, 3), _eye(2, 3), None, "covs"),
        (torch.zeros(2, 2, 3), torch.ones(2, 2, 3, 3), None, "covs"),  # singular
        (torch.tensor([[[0.0], [math.nan]]]), torch.ones(1, 2, 1, 1), None, "means"),
        (torch.zeros(2, 2, 1), torch.ones(2, 2, 1, 1), torch.zeros(3), "log_weights"),
        (
            torch.zeros(2, 2, 1),
            torch.ones(2, 2, 1, 1),
            torch.tensor([0.0, math.nan]),
            "log_weights",
        ),
    ],
)
def test_mixture_validation(means, covs, lw, name):
    with pytest.raises(ValueError, match=name):
        eds.GaussianMixturePreference(means, covs, lw)


def test_mixture_log_weights_normalised_here():
    m = eds.GaussianMixturePreference(
        torch.zeros(2, 2, 1), torch.ones(2, 2, 1, 1), torch.tensor([0.0, math.log(3.0)])
    )
    assert torch.allclose(m.components().log_weights.exp(), torch.tensor([[0.25, 0.75]] * 2))


# -- dtype and device ---------------------------------------------------------------------


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("rep", REPS)
def test_float32_agrees_with_float64(rep, d, make_pref):
    p64 = make_pref(rep, d, torch.float64)
    p32 = p64.to(torch.float32)
    assert p32.dtype == torch.float32
    x = torch.randn(2, 6, d, generator=torch.Generator().manual_seed(0), dtype=F64)
    for f in (lambda p: p.mean(), lambda p: p.covariance(), lambda p: p.flexibility()):
        np.testing.assert_allclose(_np(f(p32)), _np(f(p64)), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        _np(p32.log_prob(x.float())), _np(p64.log_prob(x)), rtol=1e-5, atol=1e-5
    )
    np.testing.assert_allclose(_np(p32.kurtosis()), _np(p64.kurtosis()), rtol=1e-4)


def _device_checks(p, device):
    assert p.device == torch.device(device)
    g = torch.Generator().manual_seed(0)
    outs = [
        p.mean(),
        p.covariance(),
        p.flexibility(),
        p.skewness(),
        p.kurtosis(),
        p.sample(8, generator=g),
        p.log_prob(p.mean()[:, None]),
    ]
    for out in outs:
        assert out.device.type == torch.device(device).type


@pytest.mark.parametrize("rep", REPS)
def test_outputs_stay_on_cpu(rep, make_pref):
    _device_checks(make_pref(rep, 2).to(device="cpu"), "cpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("rep", REPS)
def test_outputs_stay_on_cuda(rep, make_pref):
    p = make_pref(rep, 2).to(device="cuda")
    _device_checks(p, "cuda")
    prior = make_pref("gaussian", 2).to(device="cuda")
    q = eds.ParticlePreference.from_preference(prior, 100, torch.Generator().manual_seed(0))
    assert q.device.type == "cuda" and q.bandwidth.device.type == "cuda"
