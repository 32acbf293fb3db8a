"""Tests for the top-level ``kernels`` package: densities, Gram matrices, product integrals,
bandwidth rules and temporal kernels, against scipy, numpy loops and textbook formulas.

Tolerances: float64 results are compared to 1e-10 relative (pure floating-point round-off of
a few dozen operations); float32 results to 1e-5 relative / 1e-5 absolute on log values of
order 1-10 (float32 has eps = 1.2e-7, amplified by the condition number of the covariance,
kept below ~10 here). Numerical integrals are run to 1e-12 and compared to 1e-8 relative.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats

import kernels

# One intra-op thread: thousands of tiny torch calls here, on a shared two-core machine
# (see the ``single_thread`` fixture).
pytestmark = pytest.mark.usefixtures("single_thread")

DTYPES = [torch.float32, torch.float64]
DIMS = [1, 2, 3]
KINDS = ["iso", "diag", "full"]


def _tols(dtype):
    return (
        {"rtol": 1e-5, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 1e-10, "atol": 1e-12}
    )


def _random_cov(kind: str, d: int, batch: tuple[int, ...], rng: np.random.Generator):
    """A bandwidth of ``kind`` (numpy, float64) and its full matrices ``batch + (d, d)``."""
    if kind == "iso":
        v = rng.uniform(0.3, 1.5, size=batch)
        return v, v[..., None, None] * np.eye(d)
    if kind == "diag":
        v = rng.uniform(0.3, 1.5, size=(*batch, d))
        return v, v[..., :, None] * np.eye(d)
    A = rng.normal(size=(*batch, d, d))
    full = 0.3 * A @ np.swapaxes(A, -1, -2) / d + 0.5 * np.eye(d)
    return full, full


# -- log_normal_pdf -----------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", KINDS)
def test_log_normal_pdf_matches_scipy(kind, d, dtype, np_rng):
    cov, full = _random_cov(kind, d, (), np_rng)
    diff = np_rng.normal(size=(7, d))
    got = kernels.log_normal_pdf(
        torch.as_tensor(diff, dtype=dtype), torch.as_tensor(cov, dtype=dtype), kind
    )
    want = stats.multivariate_normal(np.zeros(d), full).logpdf(diff)
    assert got.shape == (7,) and got.dtype == dtype
    np.testing.assert_allclose(got.double().numpy(), want, **_tols(dtype))


@pytest.mark.parametrize("kind", KINDS)
def test_log_normal_pdf_broadcasts_batched_covariances(kind, np_rng):
    d = 2
    cov, full = _random_cov(kind, d, (3,), np_rng)
    diff = np_rng.normal(size=(4, 3, d))
    got = kernels.log_normal_pdf(torch.as_tensor(diff), torch.as_tensor(cov), kind)
    assert got.shape == (4, 3)
    for i in range(4):
        for j in range(3):
            want = stats.multivariate_normal(np.zeros(d), full[j]).logpdf(diff[i, j])
            assert float(got[i, j]) == pytest.approx(want, rel=1e-10)


def test_log_normal_pdf_rejects_unknown_kind():
    with pytest.raises(ValueError, match="kind"):
        kernels.log_normal_pdf(torch.zeros(2), torch.ones(()), kind="banded")


# -- Gram matrices ------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", KINDS)
def test_gram_shape_and_direct_loop(kind, d, dtype, np_rng):
    batch, n, m = (2, 3), 4, 5
    cov, full = _random_cov(kind, d, batch, np_rng)
    x = np_rng.normal(size=(*batch, n, d))
    y = np_rng.normal(size=(*batch, m, d))
    tx, ty, tc = (torch.as_tensor(a, dtype=dtype) for a in (x, y, cov))
    lg = kernels.log_gaussian_gram(tx, ty, tc, kind)
    g = kernels.gaussian_gram(tx, ty, tc, kind)
    assert lg.shape == (*batch, n, m) and g.shape == (*batch, n, m)
    want = np.empty((*batch, n, m))
    for b in np.ndindex(*batch):
        mvn = stats.multivariate_normal(np.zeros(d), full[b])
        for i in range(n):
            for j in range(m):
                want[(*b, i, j)] = mvn.logpdf(x[(*b, i)] - y[(*b, j)])
    np.testing.assert_allclose(lg.double().numpy(), want, **_tols(dtype))
    np.testing.assert_allclose(g.double().numpy(), np.exp(want), **_tols(dtype))


@pytest.mark.parametrize("kind", KINDS)
def test_gram_far_from_origin_keeps_float32_precision(kind):
    """Points metres from the origin with a centimetre bandwidth: float32 must agree with
    float64 to float32 precision (the expanded |x - y|^2 must not cancel)."""
    g = torch.Generator().manual_seed(3)
    d = 2
    x = 0.05 * torch.randn(30, d, generator=g, dtype=torch.float64) + 20.0
    y = 0.05 * torch.randn(40, d, generator=g, dtype=torch.float64) + 20.0
    var = {
        "iso": torch.tensor(0.02**2),
        "diag": torch.full((d,), 0.02**2),
        "full": 0.02**2 * torch.eye(d),
    }[kind].double()
    ref = kernels.log_gaussian_gram(x, y, var, kind)
    got = kernels.log_gaussian_gram(x.float(), y.float(), var.float(), kind).double()
    # |z|^2 / h^2 has an absolute error ~ 2 |z| * (ulp of x ~ 2e-6) / h ~ 1e-3 at |z| ~ 10.
    assert (got - ref).abs().max() < 2e-3


def test_gram_rejects_mismatched_dimension():
    with pytest.raises(ValueError, match="same last dimension"):
        kernels.log_gaussian_gram(torch.zeros(3, 2), torch.zeros(4, 3), torch.ones(()))


# -- product integral ---------------------------------------------------------------------


def _np_pdf(mean, cov):
    inv, det = np.linalg.inv(cov), np.linalg.det(cov)
    d = len(mean)
    c = 1.0 / math.sqrt((2 * math.pi) ** d * det)

    def f(*x):
        z = np.array(x) - mean
        return c * math.exp(-0.5 * z @ inv @ z)

    return f


@pytest.mark.parametrize("kind", KINDS)
def test_product_integral_quad_1d(kind, np_rng):
    a, b = np_rng.normal(size=1), np_rng.normal(size=1) + 0.7
    ca, fa = _random_cov(kind, 1, (), np_rng)
    cb, fb = _random_cov(kind, 1, (), np_rng)
    pa, pb = _np_pdf(a, fa), _np_pdf(b, fb)
    want, _ = integrate.quad(
        lambda x: pa(x) * pb(x), -30, 30, epsabs=1e-14, epsrel=1e-12, points=[a[0], b[0]], limit=200
    )
    got = kernels.log_gaussian_product_integral(
        torch.as_tensor(a), torch.as_tensor(ca), torch.as_tensor(b), torch.as_tensor(cb), kind
    ).exp()
    assert float(got) == pytest.approx(want, rel=1e-8)


@pytest.mark.parametrize("kind", KINDS)
def test_product_integral_dblquad_2d(kind, np_rng):
    a, b = np_rng.normal(size=2), np_rng.normal(size=2) * 0.5 + 0.4
    ca, fa = _random_cov(kind, 2, (), np_rng)
    cb, fb = _random_cov(kind, 2, (), np_rng)
    pa, pb = _np_pdf(a, fa), _np_pdf(b, fb)
    want, _ = integrate.dblquad(
        lambda y, x: pa(x, y) * pb(x, y), -8, 8, -8, 8, epsabs=1e-11, epsrel=1e-9
    )
    got = kernels.log_gaussian_product_integral(
        torch.as_tensor(a), torch.as_tensor(ca), torch.as_tensor(b), torch.as_tensor(cb), kind
    ).exp()
    assert float(got) == pytest.approx(want, rel=1e-7)


# -- bandwidth rules ----------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("weighted", [False, True])
def test_scott_silverman_textbook(weighted, d, dtype, np_rng):
    T, n = 3, 200
    x = np_rng.normal(size=(T, n, d)) * np.array([1.0, 2.0, 0.5])[:d]
    lw = np_rng.normal(size=(T, n)) if weighted else np.zeros((T, n))
    tx, tlw = torch.as_tensor(x, dtype=dtype), torch.as_tensor(lw, dtype=dtype)
    arg = tlw if weighted else None
    scott, silver = kernels.scott(tx, arg), kernels.silverman(tx, arg)
    assert scott.shape == (T,) and silver.shape == (T,)
    for t in range(T):
        w = np.exp(lw[t] - lw[t].max())
        w /= w.sum()
        n_eff = 1.0 / np.sum(w**2)
        if not weighted:
            assert n_eff == pytest.approx(n)
        # np.cov with aweights and ddof=1 is the standard unbiased weighted covariance.
        cov = np.atleast_2d(np.cov(x[t].T, aweights=w, ddof=1))
        sigma = math.sqrt(np.trace(cov) / d)
        want_scott = sigma * n_eff ** (-1.0 / (d + 4))
        want_silver = sigma * (4.0 / ((d + 2) * n_eff)) ** (1.0 / (d + 4))
        rtol = 1e-5 if dtype == torch.float32 else 1e-10
        assert float(scott[t]) == pytest.approx(want_scott, rel=rtol)
        assert float(silver[t]) == pytest.approx(want_silver, rel=rtol)


def test_effective_sample_size():
    n = 17
    uniform = torch.zeros(4, n, dtype=torch.float64)
    np.testing.assert_allclose(kernels.effective_sample_size(uniform).numpy(), n, rtol=1e-12)
    np.testing.assert_allclose(
        kernels.effective_sample_size(uniform - 3.7).numpy(), n, rtol=1e-12
    )  # unnormalised uniform
    g = torch.Generator().manual_seed(1)
    lw = torch.randn(4, n, generator=g, dtype=torch.float64)
    w = torch.softmax(lw, -1)
    np.testing.assert_allclose(
        kernels.effective_sample_size(lw).numpy(), (1.0 / (w**2).sum(-1)).numpy(), rtol=1e-12
    )
    raw = lw.exp()
    np.testing.assert_allclose(
        kernels.effective_sample_size(lw).numpy(),
        (raw.sum(-1) ** 2 / (raw**2).sum(-1)).numpy(),
        rtol=1e-12,
    )
    one = torch.tensor([0.0, -math.inf, -math.inf], dtype=torch.float64)
    assert float(kernels.effective_sample_size(one)) == pytest.approx(1.0)


def test_bandwidth_rules_registry():
    assert set(kernels.BANDWIDTH_RULES) == {"scott", "silverman"}
    x = torch.randn(2, 50, 2, generator=torch.Generator().manual_seed(0))
    assert torch.equal(kernels.BANDWIDTH_RULES["scott"](x, None), kernels.scott(x))


# -- temporal kernels ---------------------------------------------------------------------


@pytest.mark.parametrize("name", ["se", "matern52"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_temporal_kernels_symmetric_psd(name, dtype):
    k = kernels.TEMPORAL_KERNELS[name]
    t = torch.linspace(0.0, 5.0, 26, dtype=dtype)
    K = k(t, t, lengthscale=0.8, variance=2.5)
    assert K.shape == (26, 26) and K.dtype == dtype
    assert torch.allclose(K, K.T)
    eig = torch.linalg.eigvalsh(K.double())
    assert float(eig.min()) > -1e-5 * float(eig.max())
    assert torch.allclose(torch.diagonal(K), torch.full((26,), 2.5, dtype=dtype))
    # Batched and rectangular.
    t2 = torch.rand(3, 4, generator=torch.Generator().manual_seed(0), dtype=dtype)
    assert k(t2, t2[:, :2]).shape == (3, 4, 2)


@pytest.mark.parametrize("lengthscale", [0.3, 1.0, 2.5])
def test_temporal_kernels_known_values(lengthscale):
    t0 = torch.tensor([0.0], dtype=torch.float64)
    t1 = torch.tensor([lengthscale], dtype=torch.float64)
    s2 = 1.7
    se = kernels.squared_exponential(t0, t1, lengthscale, s2)
    m52 = kernels.matern52(t0, t1, lengthscale, s2)
    r5 = math.sqrt(5.0)
    assert float(se) == pytest.approx(s2 * math.exp(-0.5), rel=1e-12)
    assert float(m52) == pytest.approx(s2 * (1 + r5 + 5.0 / 3.0) * math.exp(-r5), rel=1e-12)
    assert float(kernels.squared_exponential(t0, t0, lengthscale, s2)) == pytest.approx(s2)
    assert float(kernels.matern52(t0, t0, lengthscale, s2)) == pytest.approx(s2)


@pytest.mark.parametrize("name", ["se", "matern52"])
def test_temporal_kernels_reject_bad_lengthscale(name):
    t = torch.zeros(3)
    with pytest.raises(ValueError, match="lengthscale"):
        kernels.TEMPORAL_KERNELS[name](t, t, lengthscale=0.0)
