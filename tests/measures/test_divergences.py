"""Tests for ergodic_dso.measures.divergences: KL (closed, weights, plug-in, sample), the kernel
ergodic metric and W2, against textbook formulas, numerical integration, POT and Monte
Carlo, with gradient checks.

Tolerances:

* closed forms against independent numpy formulas: 1e-10 relative (float64), 1e-5 with an
  absolute floor of 1e-6 (float32; KL is a difference of O(1) terms, so its absolute error
  is what float32 controls);
* against numerical integration (quad in 1-D, a fine tensor grid in 2-D, ~1e-10 accurate):
  1e-7 (float64) / 1e-4 (float32);
* sample estimates: ``"sample"`` within 4 standard errors of the log-ratio's mean; the KDE
  ``"plugin"`` with 4000 particles within 5 % (1-D) and 6 % (2-D) of the closed form: it
  has a Monte Carlo error of ~1 % and a positive smoothing/self-term bias (~3 % in 2-D);
* W2 of 1500-point quasi-Monte Carlo (scrambled Sobol) Gaussian samples by POT against
  Bures: 3 % relative (the empirical measures' own W2 bias is ~1 % at this size, far
  smaller than for i.i.d. samples, whose bias in 2-D decays only like log(n) / n).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import ot
import pytest
import scipy.linalg
import torch
from scipy import integrate
from torch.autograd import gradcheck

import ergodic_dso as eds
from ergodic_dso.measures.divergences import kl_gaussian

# One intra-op thread: thousands of tiny torch calls here, on a shared two-core machine
# (see the ``single_thread`` fixture).
pytestmark = pytest.mark.usefixtures("single_thread")

DTYPES = [torch.float32, torch.float64]
DIMS = [1, 2, 3]
REPS = ["gaussian", "particles", "mixture"]
PAIRS = list(itertools.product(REPS, REPS))
F64 = torch.float64


def _np(t):
    return t.detach().double().cpu().numpy()


def _tol(dtype):
    return {"rel": 1e-5, "abs": 1e-6} if dtype == torch.float32 else {"rel": 1e-10, "abs": 1e-13}


def _np_kl(mp, Sp, mq, Sq):
    d = len(mp)
    iq = np.linalg.inv(Sq)
    diff = mq - mp
    return 0.5 * (
        np.trace(iq @ Sp)
        + diff @ iq @ diff
        - d
        + np.log(np.linalg.det(Sq))
        - np.log(np.linalg.det(Sp))
    )


def _gauss_pair(d, dtype=F64):
    A = torch.tensor([[0.5, 0.1, 0.05], [0.1, 0.3, -0.02], [0.05, -0.02, 0.4]], dtype=F64)
    B = torch.tensor([[0.8, -0.1, 0.0], [-0.1, 0.6, 0.1], [0.0, 0.1, 0.5]], dtype=F64)
    mp = torch.zeros(1, d, dtype=F64)
    mq = torch.tensor([[0.5, -0.3, 0.2]], dtype=F64)[:, :d]
    P = eds.GaussianPreference(mp, A[None, :d, :d])
    Q = eds.GaussianPreference(mq, B[None, :d, :d])
    return P.to(dtype), Q.to(dtype)


# -- KL: closed form ----------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", DIMS)
def test_kl_gaussian_textbook(d, dtype, make_pref):
    p = make_pref("gaussian", d, dtype, T=3, seed=1)
    q = make_pref("gaussian", d, dtype, T=3, seed=2)
    for got in (eds.kl(p, q), eds.kl(p, q, method="closed"), kl_gaussian(p, q)):
        assert got.shape == (3,) and got.dtype == dtype
        for t in range(3):
            want = _np_kl(
                _np(p.mean()[t]), _np(p.covariance()[t]), _np(q.mean()[t]), _np(q.covariance()[t])
            )
            assert float(got[t]) == pytest.approx(want, **_tol(dtype))


def test_kl_gaussian_quad_1d():
    p = eds.GaussianPreference(torch.tensor([[0.3]], dtype=F64), torch.tensor([[[0.4]]], dtype=F64))
    q = eds.GaussianPreference(
        torch.tensor([[-0.5]], dtype=F64), torch.tensor([[[1.3]]], dtype=F64)
    )

    def f(x):
        pts = torch.tensor([[[x]]], dtype=F64)
        lp, lq = float(p.log_prob(pts)), float(q.log_prob(pts))
        return math.exp(lp) * (lp - lq)

    want, _ = integrate.quad(f, -12, 12, epsabs=1e-12, epsrel=1e-11)
    assert float(eds.kl(p, q)[0]) == pytest.approx(want, rel=1e-8)


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_divergences_nonnegative_and_zero_for_identical(pair, d, make_pref):
    p = make_pref(pair[0], d, seed=1, N=20, K=2)
    q = make_pref(pair[1], d, seed=2, N=20, K=2)
    assert bool((eds.ergodic_metric(p, q) >= 0).all())
    assert torch.allclose(eds.ergodic_metric(p, p), torch.zeros(p.T, dtype=F64), atol=1e-12)
    if pair[0] == "gaussian" and pair[1] == "gaussian":
        assert bool((eds.kl(p, q) > 0).all())
        assert torch.allclose(eds.kl(p, p), torch.zeros(p.T, dtype=F64), atol=1e-12)
        assert torch.allclose(eds.wasserstein2(p, p), torch.zeros(p.T, dtype=F64), atol=1e-7)
        assert bool((eds.wasserstein2(p, q) > 0).all())
    if pair[0] == "particles":
        assert torch.equal(eds.kl(p, p), torch.zeros(p.T, dtype=F64))  # weights form
        assert torch.allclose(eds.kl(p, p, method="plugin"), torch.zeros(p.T, dtype=F64))
    if pair[0] == "mixture":
        assert torch.allclose(eds.kl(p, p), torch.zeros(p.T, dtype=F64), atol=1e-12)


# -- KL: weights, plug-in and sample forms ------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_kl_weights_form(dtype):
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 6, 2, generator=g, dtype=F64)
    lw = torch.randn(2, 6, generator=g, dtype=F64)
    lw[0, 2] = -math.inf  # a zero weight in p contributes nothing
    lv = torch.randn(2, 6, generator=g, dtype=F64)
    p = eds.ParticlePreference(x, lw, 0.2, normalize=True).to(dtype)
    q = eds.ParticlePreference(x, lv, 0.3, normalize=True).to(dtype)
    got = eds.kl(p, q)
    same = eds.kl(p, q, method="weights")
    assert torch.equal(got, same)
    w, v = _np(p.weights), _np(q.weights)
    for t in range(2):
        m = w[t] > 0
        want = np.sum(w[t][m] * np.log(w[t][m] / v[t][m]))
        assert float(got[t]) == pytest.approx(want, **_tol(dtype))
    assert bool((got > 0).all())
    # A copy of the particle tensor is the same support too.
    q2 = eds.ParticlePreference(x.clone().to(dtype), lv, 0.3, normalize=True)
    assert torch.allclose(eds.kl(p, q2), got)


def test_kl_weights_gradient_finite_with_zero_weights():
    x = torch.randn(1, 5, 1, generator=torch.Generator().manual_seed(0), dtype=F64)
    lw = torch.tensor([[0.3, -math.inf, 0.0, -0.2, 0.1]], dtype=F64, requires_grad=True)
    lv = torch.tensor([[0.1, 0.2, -0.3, 0.0, 0.4]], dtype=F64, requires_grad=True)
    k = eds.kl(
        eds.ParticlePreference(x, lw, 0.3, normalize=True),
        eds.ParticlePreference(x, lv, 0.3, normalize=True),
    )
    k.sum().backward()
    assert bool(torch.isfinite(lw.grad).all()) and bool(torch.isfinite(lv.grad).all())
    assert float(lw.grad[0, 1]) == 0.0


@pytest.mark.parametrize("d, rtol", [(1, 0.05), (2, 0.06)])
def test_kl_plugin_converges(d, rtol):
    P, Q = _gauss_pair(d)
    p = eds.ParticlePreference(P.sample(4000, generator=torch.Generator().manual_seed(1)))
    assert eds.kl(p, Q).shape == (1,)
    assert float(eds.kl(p, Q)[0]) == pytest.approx(float(eds.kl(P, Q)[0]), rel=rtol)
    assert torch.equal(eds.kl(p, Q), eds.kl(p, Q, method="plugin"))
    # Moved particles against a particle prior also use the plug-in form.
    q = eds.ParticlePreference(Q.sample(2000, generator=torch.Generator().manual_seed(2)))
    assert float(eds.kl(p, q)[0]) == pytest.approx(float(eds.kl(P, Q)[0]), rel=2 * rtol)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_kl_sample_converges(d):
    P, Q = _gauss_pair(d)
    n = 20_000
    got = float(eds.kl(P, Q, method="sample", n_samples=n)[0])
    exact = float(eds.kl(P, Q)[0])
    x = P.sample(n, generator=torch.Generator().manual_seed(99))
    se = float((P.log_prob(x) - Q.log_prob(x)).std()) / math.sqrt(n)
    assert abs(got - exact) < 4 * se
    # Deterministic (a fixed seed) and differentiable.
    assert got == float(eds.kl(P, Q, method="sample", n_samples=n)[0])


def test_kl_sample_mixture_against_quad_1d(make_pref):
    """KL(mixture || Gaussian) has no closed form: the sample method against quad."""
    m = make_pref("mixture", 1, T=1, K=3, seed=4)
    q = make_pref("gaussian", 1, T=1, seed=5)
    n = 50_000
    got = float(eds.kl(m, q)[0])  # "auto" picks "sample"
    assert got == float(eds.kl(m, q, method="sample")[0])
    got = float(eds.kl(m, q, n_samples=n)[0])

    def f(x):
        pts = torch.tensor([[[x]]], dtype=F64)
        lp, lq = float(m.log_prob(pts)), float(q.log_prob(pts))
        return math.exp(lp) * (lp - lq)

    want, _ = integrate.quad(f, -12, 12, epsabs=1e-11, epsrel=1e-10, limit=200)
    x = m.sample(n, generator=torch.Generator().manual_seed(7))
    se = float((m.log_prob(x) - q.log_prob(x)).std()) / math.sqrt(n)
    assert abs(got - want) < 4 * se


# -- W2 -----------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_w2_bures_1d_formula(dtype):
    m1, m2 = torch.tensor([[0.3], [1.0]]), torch.tensor([[-0.4], [1.0]])
    s1, s2 = torch.tensor([0.5, 0.7]), torch.tensor([1.2, 0.7])
    p = eds.GaussianPreference(m1.to(dtype), (s1**2)[:, None, None].to(dtype))
    q = eds.GaussianPreference(m2.to(dtype), (s2**2)[:, None, None].to(dtype))
    want = ((m1 - m2) ** 2).squeeze(-1) + (s1 - s2) ** 2
    got = eds.wasserstein2(p, q)
    assert got.shape == (2,) and got.dtype == dtype
    np.testing.assert_allclose(_np(got), _np(want), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", [2, 3])
def test_w2_bures_matrix_formula(d, dtype, make_pref):
    p = make_pref("gaussian", d, dtype, seed=1)
    q = make_pref("gaussian", d, dtype, seed=2)
    got = eds.wasserstein2(p, q)
    for t in range(p.T):
        Sp, Sq = _np(p.covariance()[t]), _np(q.covariance()[t])
        rq = scipy.linalg.sqrtm(Sq).real
        cross = scipy.linalg.sqrtm(rq @ Sp @ rq).real
        diff = _np(p.mean()[t] - q.mean()[t])
        want = diff @ diff + np.trace(Sp) + np.trace(Sq) - 2 * np.trace(cross)
        assert float(got[t]) == pytest.approx(want, **_tol(dtype))
    np.testing.assert_allclose(_np(eds.wasserstein2(q, p)), _np(got), rtol=1e-5)


def _sobol_gaussian(P, n: int, seed: int) -> torch.Tensor:
    """``n`` scrambled-Sobol (quasi-Monte Carlo) draws of a one-step Gaussian, ``(1, n, d)``."""
    u = torch.quasirandom.SobolEngine(P.d, scramble=True, seed=seed).draw(n, dtype=F64)
    z = torch.special.ndtri(u.clamp(1e-12, 1 - 1e-12))
    return (P.mean()[0] + z @ P.cholesky[0].T)[None]


def test_w2_bures_against_pot_2d():
    P, Q = _gauss_pair(2)
    x, y = _sobol_gaussian(P, 1500, 0), _sobol_gaussian(Q, 1500, 1)
    a = np.full(1500, 1 / 1500)
    direct = ot.emd2(a, a, ot.dist(_np(x[0]), _np(y[0])), numItermax=10_000_000)
    exact = float(eds.wasserstein2(P, Q)[0])
    assert direct == pytest.approx(exact, rel=0.03)
    lib = eds.wasserstein2(eds.ParticlePreference(x, None, 0.1), eds.ParticlePreference(y))
    assert float(lib[0]) == pytest.approx(direct, rel=1e-9)


def test_w2_particles_many_points_is_optimal():
    """Exact OT in 1-D is the sorted coupling; POT's default iteration cap stops short of it
    from ~2500 points on, so the library must raise the cap."""
    g = torch.Generator().manual_seed(0)
    n = 2500
    x = torch.randn(1, n, 1, generator=g, dtype=F64)
    y = 1.2 * torch.randn(1, n, 1, generator=g, dtype=F64) + 0.5
    want = ((x[0, :, 0].sort().values - y[0, :, 0].sort().values) ** 2).mean()
    got = eds.wasserstein2(eds.ParticlePreference(x, None, 0.1), eds.ParticlePreference(y))
    assert float(got[0]) == pytest.approx(float(want), rel=1e-9)


@pytest.mark.parametrize(
    "pair",
    [("particles", "particles"), ("gaussian", "particles"), ("mixture", "gaussian")],
    ids=lambda p: "-".join(p),
)
def test_w2_point_sets_equal_direct_emd(pair, make_pref):
    p = make_pref(pair[0], 2, seed=1, N=30, K=2)
    q = make_pref(pair[1], 2, seed=2, N=25, K=2)
    got = eds.wasserstein2(p, q, n_samples=64)
    from ergodic_dso.measures.divergences import _points

    (xp, wp), (xq, wq) = _points(p, 64), _points(q, 64)
    for t in range(p.T):
        M = ot.dist(_np(xp[t]), _np(xq[t]))
        want = ot.emd2(_np(wp[t]) / _np(wp[t]).sum(), _np(wq[t]) / _np(wq[t]).sum(), M)
        assert float(got[t]) == pytest.approx(want, rel=1e-9)


# -- ergodic metric -----------------------------------------------------------------------


@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_ergodic_metric_quad_1d(pair, make_pref):
    p = make_pref(pair[0], 1, seed=1, N=8, K=2)
    q = make_pref(pair[1], 1, seed=2, N=7, K=3)
    got = eds.ergodic_metric(p, q)
    assert got.shape == (p.T,)
    for t in range(p.T):

        def f(x, t=t):
            pts = torch.full((p.T, 1, 1), x, dtype=F64)
            return (float(p.prob(pts)[t, 0]) - float(q.prob(pts)[t, 0])) ** 2

        want, _ = integrate.quad(f, -12, 12, epsabs=1e-11, epsrel=1e-10, limit=200)
        assert float(got[t]) == pytest.approx(want, rel=1e-7, abs=1e-10)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_ergodic_metric_grid_2d(pair, dtype, make_pref, grid_points):
    p = make_pref(pair[0], 2, dtype, seed=1, N=8, K=2)
    q = make_pref(pair[1], 2, dtype, seed=2, N=7, K=3)
    pts, vol = grid_points(-7.0, 7.0, 201, 2, p.T, dtype)
    want = ((p.prob(pts).double() - q.prob(pts).double()) ** 2).sum(-1) * vol
    tol = {"rtol": 1e-4, "atol": 1e-6} if dtype == torch.float32 else {"rtol": 1e-7, "atol": 1e-10}
    np.testing.assert_allclose(_np(eds.ergodic_metric(p, q)), want.numpy(), **tol)


# -- gradients ----------------------------------------------------------------------------


def _params(rep: str, d: int, T: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape, scale=1.0):
        return (scale * torch.randn(*shape, generator=g, dtype=F64)).requires_grad_()

    def chol(*batch):
        L = 0.3 * torch.randn(*batch, d, d, generator=g, dtype=F64).tril(-1)
        return (L + 0.7 * torch.eye(d, dtype=F64)).requires_grad_()

    if rep == "gaussian":

        def build(m, L):
            L = L.tril()
            return eds.GaussianPreference(m, L @ L.mT)

        return (rnd(T, d, scale=0.5), chol(T)), build
    if rep == "particles":

        def build(x, lw, h):
            return eds.ParticlePreference(x, lw, h, normalize=True)

        h = torch.full((T,), 0.4, dtype=F64).requires_grad_()
        return (rnd(T, 4, d, scale=0.6), rnd(T, 4, scale=0.5), h), build

    def build(m, L, lw):
        L = L.tril()
        return eds.GaussianMixturePreference(m, L @ L.mT, lw)

    return (rnd(T, 2, d, scale=0.6), chol(T, 2), rnd(T, 2, scale=0.5)), build


@pytest.mark.parametrize("d", [1, 2, 3])
def test_gradcheck_kl_closed(d):
    (ip, bp), (iq, bq) = _params("gaussian", d, seed=1), _params("gaussian", d, seed=2)
    assert gradcheck(lambda *a: eds.kl(bp(*a[:2]), bq(*a[2:])), (*ip, *iq))
    assert gradcheck(lambda *a: eds.wasserstein2(bp(*a[:2]), bq(*a[2:])), (*ip, *iq))


def test_gradcheck_kl_weights():
    x = torch.randn(2, 5, 2, generator=torch.Generator().manual_seed(0), dtype=F64)
    lw = torch.randn(2, 5, dtype=F64, generator=torch.Generator().manual_seed(1))
    lv = torch.randn(2, 5, dtype=F64, generator=torch.Generator().manual_seed(2))

    def f(lw, lv):
        p = eds.ParticlePreference(x, lw, 0.3, normalize=True)
        return eds.kl(p, eds.ParticlePreference(x, lv, 0.3, normalize=True), method="weights")

    assert gradcheck(f, (lw.requires_grad_(), lv.requires_grad_()))


@pytest.mark.parametrize("q_rep", REPS)
def test_gradcheck_kl_plugin_and_sample(q_rep):
    (iq, bq) = _params(q_rep, 2, seed=2)
    ip, bp = _params("particles", 2, seed=1)
    n = len(ip)
    assert gradcheck(lambda *a: eds.kl(bp(*a[:n]), bq(*a[n:]), method="plugin"), (*ip, *iq))
    for p_rep in ("gaussian", "mixture"):
        ip, bp = _params(p_rep, 2, seed=1)
        n = len(ip)

        def f(*a, bp=bp, n=n):
            return eds.kl(bp(*a[:n]), bq(*a[n:]), method="sample", n_samples=16)

        assert gradcheck(f, (*ip, *iq))


@pytest.mark.parametrize("d", [1, 2])
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_gradcheck_ergodic_metric(pair, d):
    ip, bp = _params(pair[0], d, seed=1)
    iq, bq = _params(pair[1], d, seed=2)
    n = len(ip)
    assert gradcheck(lambda *a: eds.ergodic_metric(bp(*a[:n]), bq(*a[n:])), (*ip, *iq))


# -- validation ---------------------------------------------------------------------------


@pytest.mark.parametrize("fn", [eds.kl, eds.ergodic_metric, eds.wasserstein2])
def test_mismatched_spaces(fn, make_pref):
    p = make_pref("gaussian", 2, T=2)
    with pytest.raises(ValueError, match="p and q"):
        fn(p, make_pref("gaussian", 2, T=3))
    with pytest.raises(ValueError, match="p and q"):
        fn(p, make_pref("gaussian", 1, T=2))
    with pytest.raises(ValueError, match="dtype"):
        fn(p, make_pref("gaussian", 2, torch.float32, T=2))


def test_kl_method_validation(make_pref):
    g, m = make_pref("gaussian", 2), make_pref("mixture", 2)
    p, q = make_pref("particles", 2, seed=1), make_pref("particles", 2, seed=2)
    with pytest.raises(ValueError, match="method"):
        eds.kl(g, g, method="exact")
    with pytest.raises(ValueError, match="closed"):
        eds.kl(g, m, method="closed")
    with pytest.raises(ValueError, match="weights"):
        eds.kl(p, q, method="weights")  # different particles
    with pytest.raises(ValueError, match="weights"):
        eds.kl(g, q, method="weights")
    with pytest.raises(ValueError, match="plugin"):
        eds.kl(g, q, method="plugin")
    with pytest.raises(ValueError, match="sample"):
        eds.kl(p, g, method="sample")
    assert torch.allclose(eds.kl(p, q), eds.kl(p, q, method="plugin"))  # auto


def test_registry():
    assert eds.DIVERGENCES == {
        "kl": eds.kl,
        "ergodic": eds.ergodic_metric,
        "wasserstein": eds.wasserstein2,
    }


# -- dtype and device ---------------------------------------------------------------------


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_float32_agrees_with_float64(pair, d, make_pref):
    p = make_pref(pair[0], d, seed=1, N=10, K=2)
    q = make_pref(pair[1], d, seed=2, N=10, K=2)
    p32, q32 = p.to(torch.float32), q.to(torch.float32)
    e32 = eds.ergodic_metric(p32, q32)
    assert e32.dtype == torch.float32
    np.testing.assert_allclose(_np(e32), _np(eds.ergodic_metric(p, q)), rtol=1e-4, atol=1e-6)
    k32 = eds.kl(p32, q32, n_samples=256)
    assert k32.dtype == torch.float32
    np.testing.assert_allclose(_np(k32), _np(eds.kl(p, q, n_samples=256)), rtol=1e-4, atol=1e-5)
    if pair == ("gaussian", "gaussian"):
        np.testing.assert_allclose(
            _np(eds.wasserstein2(p32, q32)), _np(eds.wasserstein2(p, q)), rtol=1e-4, atol=1e-6
        )


def _device_checks(p, q, device):
    for out in (eds.kl(p, q), eds.ergodic_metric(p, q), eds.wasserstein2(p, q, n_samples=32)):
        assert out.device.type == torch.device(device).type


@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_outputs_stay_on_cpu(pair, make_pref):
    _device_checks(make_pref(pair[0], 2), make_pref(pair[1], 2, seed=1), "cpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_outputs_stay_on_cuda(pair, make_pref):
    p = make_pref(pair[0], 2).to(device="cuda")
    q = make_pref(pair[1], 2, seed=1).to(device="cuda")
    _device_checks(p, q, "cuda")
    for fn in (eds.kl, eds.ergodic_metric):
        np.testing.assert_allclose(
            _np(fn(p, q)), _np(fn(p.to(device="cpu"), q.to(device="cpu"))), rtol=1e-8
        )
