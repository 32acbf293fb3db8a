"""Tests for ergodic_dso.measures (overlaps and walls): overlaps, collision probabilities and
wall masses, against numerical integration, direct formulas and Monte Carlo, with gradient checks.

Tolerances:

* closed forms against direct formulas (scipy densities in loops): 1e-10 relative in
  float64, 1e-5 in float32 (round-off only);
* against numerical integration of ``p(x) q(x)`` (quad in 1-D, a fine tensor grid in 2-D,
  both accurate to ~1e-10 on these smooth integrands): 1e-7 relative (float64), 1e-4
  (float32, the densities' own round-off);
* particle overlaps of 6000 draws per Gaussian against the Gaussian overlap: 5 % relative;
  the estimator's standard error is ~1.3 % and the bandwidth's bias (2 h^2 added to a
  covariance of ~0.7) ~0.3 %, so this is ~3.5 standard errors;
* Monte Carlo estimates (seeded, 10^6 draws): wall masses to 3 standard errors
  ``sqrt(p (1 - p) / n)``; collision probabilities (2 10^6 draws) to 4 standard errors plus
  the small-radius bias of ``V_d(rho) <p, q>``, bounded by
  ``rho^2 |Laplacian f / f| / (2 (d + 2))``, at most 2 % here;
* wall masses of full covariances (Genz conditioning with 24-point Gauss-Legendre) against
  scipy's ``multivariate_normal.cdf``: 2e-6 absolute, the documented ~1e-6 accuracy.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats
from torch.autograd import gradcheck

import ergodic_dso as eds

# One intra-op thread: thousands of tiny torch calls here, on a shared two-core machine
# (see the ``single_thread`` fixture).
pytestmark = pytest.mark.usefixtures("single_thread")

DTYPES = [torch.float32, torch.float64]
REPS = ["gaussian", "particles", "mixture"]
PAIRS = list(itertools.product(REPS, REPS))
F64 = torch.float64


def _np(t):
    return t.detach().double().cpu().numpy()


def _rtol(dtype):
    return 1e-5 if dtype == torch.float32 else 1e-10


# -- overlap: closed forms ----------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", [1, 2, 3])
def test_overlap_gaussian_gaussian_formula(d, dtype, make_pref):
    p = make_pref("gaussian", d, dtype, seed=1)
    q = make_pref("gaussian", d, dtype, seed=2)
    got = eds.overlap(p, q)
    assert got.shape == (p.T,) and got.dtype == dtype
    for t in range(p.T):
        cov = _np(p.covariance()[t] + q.covariance()[t])
        want = stats.multivariate_normal(np.zeros(d), cov).pdf(_np(p.mean()[t] - q.mean()[t]))
        assert float(got[t]) == pytest.approx(want, rel=_rtol(dtype))


def _direct_overlap(p, q, t: int, extra: float = 0.0) -> float:
    """``sum_{k,l} w_k v_l N(m_k - n_l; 0, C_k + D_l + extra I)`` written out with scipy."""

    def comps(r):
        c = r.components()
        full = _np(c.full_cov()[t])
        K = c.means.shape[1]
        covs = [full[0 if full.shape[0] == 1 else k] for k in range(K)]
        return _np(c.means[t]), np.exp(_np(c.log_weights[t])), covs

    (ma, wa, ca), (mb, wb, cb) = comps(p), comps(q)
    d = p.d
    tot = 0.0
    for k in range(len(wa)):
        for j in range(len(wb)):
            cov = ca[k] + cb[j] + extra * np.eye(d)
            tot += wa[k] * wb[j] * stats.multivariate_normal(np.zeros(d), cov).pdf(ma[k] - mb[j])
    return tot


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_overlap_matches_direct_sum(pair, d, dtype, make_pref):
    p = make_pref(pair[0], d, dtype, seed=1, N=6, K=2)
    q = make_pref(pair[1], d, dtype, seed=2, N=5, K=3)
    got = eds.overlap(p, q)
    log = eds.log_overlap(p, q)
    for t in range(p.T):
        want = _direct_overlap(p, q, t)
        assert float(got[t]) == pytest.approx(want, rel=_rtol(dtype))
        assert float(log[t]) == pytest.approx(math.log(want), rel=_rtol(dtype), abs=1e-5)
    np.testing.assert_allclose(_np(eds.overlap(q, p)), _np(got), rtol=_rtol(dtype))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_overlap_quad_1d(pair, dtype, make_pref):
    p = make_pref(pair[0], 1, dtype, seed=1, N=8, K=2)
    q = make_pref(pair[1], 1, dtype, seed=2, N=7, K=3)
    got = eds.overlap(p, q)
    eps = 1e-6 if dtype == torch.float32 else 1e-11
    for t in range(p.T):

        def f(x, t=t):
            pts = torch.full((p.T, 1, 1), x, dtype=dtype)
            return float(p.prob(pts)[t, 0]) * float(q.prob(pts)[t, 0])

        want, _ = integrate.quad(f, -12, 12, epsabs=eps, epsrel=eps, limit=200)
        rtol = 1e-4 if dtype == torch.float32 else 1e-7
        assert float(got[t]) == pytest.approx(want, rel=rtol)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_overlap_grid_2d(pair, dtype, make_pref, grid_points):
    p = make_pref(pair[0], 2, dtype, seed=1, N=8, K=2)
    q = make_pref(pair[1], 2, dtype, seed=2, N=7, K=3)
    pts, vol = grid_points(-7.0, 7.0, 201, 2, p.T, dtype)
    want = (p.prob(pts).double() * q.prob(pts).double()).sum(-1) * vol
    rtol = 1e-4 if dtype == torch.float32 else 1e-7
    np.testing.assert_allclose(_np(eds.overlap(p, q)), want.numpy(), rtol=rtol)


def test_dblquad_gaussian_overlap_2d():
    """One Gaussian pair by adaptive cubature, independently of the grid above."""
    mp, mq = np.array([0.2, -0.1]), np.array([-0.3, 0.4])
    cp = np.array([[0.5, 0.2], [0.2, 0.4]])
    cq = np.array([[0.3, -0.1], [-0.1, 0.6]])
    fp, fq = stats.multivariate_normal(mp, cp), stats.multivariate_normal(mq, cq)
    want, _ = integrate.dblquad(
        lambda y, x: fp.pdf([x, y]) * fq.pdf([x, y]), -6, 6, -6, 6, epsabs=1e-10, epsrel=1e-8
    )
    p = eds.GaussianPreference(torch.tensor(mp)[None], torch.tensor(cp)[None])
    q = eds.GaussianPreference(torch.tensor(mq)[None], torch.tensor(cq)[None])
    assert float(eds.overlap(p, q)[0]) == pytest.approx(want, rel=1e-7)


@pytest.mark.parametrize("d", [1, 2])
def test_particle_overlap_converges_to_gaussian_overlap(d):
    g = torch.Generator().manual_seed(4)
    A = torch.tensor([[0.5, 0.1], [0.1, 0.3]], dtype=F64)[:d, :d]
    B = torch.tensor([[0.3, -0.05], [-0.05, 0.4]], dtype=F64)[:d, :d]
    P = eds.GaussianPreference(torch.zeros(1, d, dtype=F64), A[None])
    Q = eds.GaussianPreference(torch.tensor([[0.4, -0.2]], dtype=F64)[:, :d], B[None])
    n, h, chunks = 6000, 0.05, 3
    p = eds.ParticlePreference(P.sample(n, generator=g), None, h)
    y = Q.sample(n, generator=g)
    # <p, q> = sum_c (1/chunks) <p, q_c> over equal chunks of q's particles (bounded memory).
    parts = [eds.overlap(p, eds.ParticlePreference(yc, None, h)) for yc in y.chunk(chunks, dim=1)]
    est = torch.stack(parts).mean(0)
    exact = eds.overlap(P, Q)
    assert float(est[0]) == pytest.approx(float(exact[0]), rel=0.05)


def test_log_overlap_is_stable_far_apart():
    p = eds.GaussianPreference(torch.zeros(1, 2, dtype=F64), 0.01 * torch.eye(2, dtype=F64)[None])
    q = eds.GaussianPreference(
        torch.tensor([[10.0, 0.0]], dtype=F64), 0.01 * torch.eye(2, dtype=F64)[None]
    )
    lo = eds.log_overlap(p, q)
    want = stats.multivariate_normal(np.zeros(2), 0.02 * np.eye(2)).logpdf([10.0, 0.0])
    assert float(lo[0]) == pytest.approx(want, rel=1e-12)
    assert float(eds.overlap(p, q)[0]) == 0.0  # underflows, the log does not


# -- collision kernel and probability -----------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_collision_width_adds_rho_squared(pair, d, dtype, make_pref):
    p = make_pref(pair[0], d, dtype, seed=1, N=5, K=2)
    q = make_pref(pair[1], d, dtype, seed=2, N=4, K=2)
    rho = 0.3
    got = eds.overlap(p, q, collision_width=rho)
    for t in range(p.T):
        want = _direct_overlap(p, q, t, extra=rho**2)
        assert float(got[t]) == pytest.approx(want, rel=_rtol(dtype))


def test_collision_width_equals_widened_bandwidth():
    """A Gaussian collision kernel of width rho is a kernel of sqrt(h^2 + rho^2) on q."""
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(2, 20, 2, generator=g, dtype=F64), torch.randn(2, 15, 2, generator=g)
    p = eds.ParticlePreference(x, None, 0.2)
    q = eds.ParticlePreference(y.double(), None, 0.1)
    wide = eds.ParticlePreference(y.double(), None, math.sqrt(0.1**2 + 0.4**2))
    assert torch.allclose(eds.overlap(p, q, 0.4), eds.overlap(p, wide), rtol=1e-12)
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="collision_width"):
            eds.overlap(p, q, collision_width=bad)


def test_ball_volume_and_conversions():
    assert eds.ball_volume(0.3, 1) == pytest.approx(0.6)
    assert eds.ball_volume(0.3, 2) == pytest.approx(math.pi * 0.09)
    assert eds.ball_volume(0.3, 3) == pytest.approx(4.0 / 3.0 * math.pi * 0.027)
    assert eds.overlap_to_probability(2.0, 0.3) == pytest.approx(2.0 * math.pi * 0.09)
    assert eds.overlap_to_probability(2.0, 0.3, d=1) == pytest.approx(1.2)
    assert eds.probability_to_overlap(0.01, 0.6) == pytest.approx(0.01 / (math.pi * 0.36))
    v = torch.tensor([0.5, 1.5], dtype=F64)
    back = eds.probability_to_overlap(eds.overlap_to_probability(v, 0.6, 3), 0.6, 3)
    assert torch.allclose(back, v)
    for bad in (0.0, 1.0, -0.1, 2.0):
        with pytest.raises(ValueError, match="probability"):
            eds.probability_to_overlap(bad, 0.6)
    with pytest.raises(ValueError, match="radius"):
        eds.ball_volume(0.0, 2)


@pytest.mark.parametrize("d, rho", [(1, 0.05), (2, 0.1), (3, 0.2)])
@pytest.mark.parametrize("rep", REPS)
def test_overlap_to_probability_monte_carlo(rep, d, rho, make_pref):
    p = make_pref(rep, d, F64, T=1, seed=1, N=20, K=2)
    q = make_pref("gaussian", d, F64, T=1, seed=2)
    n = 2_000_000
    g = torch.Generator().manual_seed(21)
    xp, xq = p.sample(n, generator=g)[0], q.sample(n, generator=g)[0]
    hit = float(((xp - xq).norm(dim=-1) < rho).double().mean())
    approx = float(eds.overlap_to_probability(eds.overlap(p, q), rho, d)[0])
    se = math.sqrt(approx * (1 - approx) / n)
    assert abs(hit - approx) < 4 * se + 0.02 * approx, (hit, approx, se)


# -- walls --------------------------------------------------------------------------------


def _boxes(d: int, overlapping: bool) -> torch.Tensor:
    lo = torch.tensor([-0.3, -0.9, -0.5], dtype=F64)[:d]
    hi = torch.tensor([0.5, 0.6, 0.4], dtype=F64)[:d]
    if not overlapping:
        return torch.stack([lo, hi])[None]
    lo2, hi2 = lo + 0.35, hi + 0.6
    return torch.stack([torch.stack([lo, hi]), torch.stack([lo2, hi2])])


def test_walls_union_cells_are_disjoint_and_cover_the_union():
    b = _boxes(2, True)
    w = eds.Walls(b)
    vol = lambda c: (c[..., 1, :] - c[..., 0, :]).prod(-1)  # noqa: E731
    inter = (torch.minimum(b[0, 1], b[1, 1]) - torch.maximum(b[0, 0], b[1, 0])).clamp_min(0)
    assert float(vol(w.cells).sum()) == pytest.approx(float(vol(b).sum() - inter.prod()))
    g = torch.Generator().manual_seed(0)
    x = torch.rand(20000, 2, generator=g, dtype=F64) * 3 - 1
    inside = ((x[:, None] >= w.cells[:, 0]) & (x[:, None] <= w.cells[:, 1])).all(-1)
    assert int(inside.sum(-1).max()) <= 1
    assert torch.equal(inside.any(-1), w.contains(x))
    single = eds.Walls(b[0])  # a (2, d) box is accepted
    assert single.boxes.shape == (1, 2, 2) and single.d == 2


@pytest.mark.parametrize(
    "boxes, match",
    [
        (torch.tensor([[[0.0, 0.0], [1.0, 0.0]]]), "boxes must have upper"),
        (torch.tensor([[[0.0, 1.0], [1.0, 0.5]]]), "boxes must have upper"),
        (torch.zeros(3, 2), "boxes"),
        (torch.zeros(2, 3, 2), "boxes"),
        (torch.tensor([[[0.0, 0.0], [1.0, math.nan]]]), "boxes"),
    ],
)
def test_walls_validation(boxes, match):
    with pytest.raises(ValueError, match=match):
        eds.Walls(boxes)


def test_wall_dimension_mismatch(make_pref):
    p = make_pref("gaussian", 2)
    with pytest.raises(ValueError, match="walls"):
        eds.wall_mass(p, _boxes(3, False))
    with pytest.raises(ValueError, match="walls"):
        eds.wall_mass(p, eds.Walls(_boxes(1, False)))


def _wall_cases():
    for d in (1, 2, 3):
        for rep in ("full", "diag", "particles", "mixture"):
            if rep == "diag" and d == 1:
                continue
            for overlapping in (False, True):
                yield rep, d, overlapping


def _wall_pref(rep: str, d: int, make_pref, dtype=F64):
    if rep == "full":
        return make_pref("gaussian", d, dtype, T=1, seed=3)
    if rep == "diag":
        var = torch.tensor([[0.3, 0.15, 0.5]], dtype=F64)[:, :d]
        mean = torch.tensor([[0.1, -0.2, 0.05]], dtype=F64)[:, :d]
        return eds.GaussianPreference(mean, torch.diag_embed(var)).to(dtype)
    if rep == "particles":
        return make_pref("particles", d, dtype, T=1, seed=3, N=25, bandwidth=0.25)
    return make_pref("mixture", d, dtype, T=1, seed=3, K=3)


@pytest.mark.parametrize("rep, d, overlapping", list(_wall_cases()))
def test_wall_mass_monte_carlo(rep, d, overlapping, make_pref):
    p = _wall_pref(rep, d, make_pref)
    walls = eds.Walls(_boxes(d, overlapping))
    n = 1_000_000
    x = p.sample(n, generator=torch.Generator().manual_seed(17))[0]
    mc = float(walls.contains(x).double().mean())
    got = eds.wall_mass(p, walls)
    assert got.shape == (1,)
    se = math.sqrt(max(mc * (1 - mc), 1e-6) / n)
    assert abs(float(got[0]) - mc) < 3 * se, (float(got[0]), mc, se)


@pytest.mark.parametrize("rep, d", [(r, d) for r, d, o in _wall_cases() if o])
def test_wall_mass_union_no_double_counting(rep, d, make_pref):
    p = _wall_pref(rep, d, make_pref)
    b = _boxes(d, True)
    lo, hi = torch.maximum(b[0, 0], b[1, 0]), torch.minimum(b[0, 1], b[1, 1])
    inter = torch.stack([lo, hi])
    ma, mb, mi = (eds.wall_mass(p, box) for box in (b[0], b[1], inter))
    tol = 1e-10 if rep in ("diag", "particles") or d == 1 else 2e-6
    assert float(eds.wall_mass(p, b)[0]) == pytest.approx(float(ma + mb - mi), abs=tol)
    # The same union passed as boxes in the other order or as a Walls object.
    assert float(eds.wall_mass(p, b.flip(0))[0]) == pytest.approx(float(ma + mb - mi), abs=tol)


def _scipy_box_mass(mean, cov, lo, hi):
    mvn = stats.multivariate_normal(mean, cov, maxpts=2_000_000, abseps=1e-10, releps=1e-10)
    return float(mvn.cdf(hi, lower_limit=lo))


@pytest.mark.parametrize("d", [1, 2, 3])
def test_wall_mass_full_covariance_matches_scipy(d, make_pref):
    p = make_pref("gaussian", d, F64, T=2, seed=5)
    b = _boxes(d, False)[0]
    got = eds.wall_mass(p, b)
    for t in range(2):
        want = _scipy_box_mass(_np(p.mean()[t]), _np(p.covariance()[t]), _np(b[0]), _np(b[1]))
        assert float(got[t]) == pytest.approx(want, abs=2e-6)


def test_wall_mass_iso_closed_form():
    """One particle at m with bandwidth h in a box: prod_k [Phi((hi-m)/h) - Phi((lo-m)/h)]."""
    x = torch.tensor([[[0.2, -0.1]]], dtype=F64)
    p = eds.ParticlePreference(x, None, 0.3)
    lo, hi = np.array([-0.3, -0.9]), np.array([0.5, 0.6])
    want = np.prod(
        stats.norm.cdf((hi - [0.2, -0.1]) / 0.3) - stats.norm.cdf((lo - [0.2, -0.1]) / 0.3)
    )
    box = torch.tensor(np.stack([lo, hi]))
    assert float(eds.wall_mass(p, box)[0]) == pytest.approx(want, rel=1e-12)
    far = torch.tensor([[5.0, 5.0], [6.0, 6.0]], dtype=F64)  # far tail, no cancellation
    tail = (
        stats.norm.sf((5 - np.array([0.2, -0.1])) / 0.3)
        - stats.norm.sf((6 - np.array([0.2, -0.1])) / 0.3)
    ).prod()
    assert float(eds.wall_mass(p, far)[0]) == pytest.approx(tail, rel=1e-8)


# -- gradients ----------------------------------------------------------------------------


def _param_builders(rep: str, d: int, T: int = 2, seed: int = 0):
    """Inputs (float64, requires_grad) and a builder ``inputs -> Preference``."""
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape, scale=1.0):
        return (scale * torch.randn(*shape, generator=g, dtype=F64)).requires_grad_()

    def chol(*batch):
        L = 0.3 * torch.randn(*batch, d, d, generator=g, dtype=F64).tril(-1)
        return (L + 0.7 * torch.eye(d, dtype=F64)).requires_grad_()

    if rep == "gaussian":
        inputs = (rnd(T, d, scale=0.5), chol(T))

        def build(m, L):
            L = L.tril()
            return eds.GaussianPreference(m, L @ L.mT)

    elif rep == "particles":
        N = 4
        inputs = (rnd(T, N, d, scale=0.6), rnd(T, N, scale=0.5), (0.4 + 0.0 * rnd(T)).detach())
        inputs[2].requires_grad_()

        def build(x, lw, h):
            return eds.ParticlePreference(x, lw, h, normalize=True)

    else:
        K = 2
        inputs = (rnd(T, K, d, scale=0.6), chol(T, K), rnd(T, K, scale=0.5))

        def build(m, L, lw):
            L = L.tril()
            return eds.GaussianMixturePreference(m, L @ L.mT, lw)

    return inputs, build


@pytest.mark.parametrize("d", [1, 2])
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_gradcheck_overlap(pair, d):
    ip, bp = _param_builders(pair[0], d, seed=1)
    iq, bq = _param_builders(pair[1], d, seed=2)
    n = len(ip)

    def f(*args):
        p, q = bp(*args[:n]), bq(*args[n:])
        return eds.overlap(p, q), eds.log_overlap(p, q), eds.overlap(p, q, collision_width=0.3)

    assert gradcheck(f, (*ip, *iq), eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("rep", REPS)
def test_gradcheck_wall_mass(rep, d):
    inputs, build = _param_builders(rep, d, seed=3)
    walls = eds.Walls(_boxes(d, True))
    assert gradcheck(lambda *a: eds.wall_mass(build(*a), walls), inputs, eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("d", [2, 3])
def test_gradcheck_wall_mass_at_diagonal_covariance(d):
    """At a diagonal covariance the mass still depends on the off-diagonal entries; the
    gradient must see that (the product-of-CDFs shortcut for diagonal matrices cannot)."""
    mean = torch.tensor([[0.1, 0.2, -0.1]], dtype=F64)[:, :d].requires_grad_()
    L = torch.diag_embed(torch.tensor([[0.5, 0.4, 0.6]], dtype=F64)[:, :d]).requires_grad_()
    walls = eds.Walls(_boxes(d, False) + 0.3)

    def f(m, L):
        L = L.tril()
        return eds.wall_mass(eds.GaussianPreference(m, L @ L.mT), walls)

    assert gradcheck(f, (mean, L), eps=1e-6, atol=1e-6)
    # And the value at the diagonal point is the exact product of CDFs either way.
    with torch.no_grad():
        no_grad = f(mean, L)
    assert torch.allclose(f(mean, L), no_grad, atol=2e-6)


# -- dtype and device ---------------------------------------------------------------------


@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("pair", PAIRS, ids=lambda p: "-".join(p))
def test_float32_agrees_with_float64(pair, d, make_pref):
    p = make_pref(pair[0], d, F64, seed=1, N=10, K=2)
    q = make_pref(pair[1], d, F64, seed=2, N=10, K=2)
    p32, q32 = p.to(torch.float32), q.to(torch.float32)
    o32 = eds.overlap(p32, q32)
    assert o32.dtype == torch.float32
    np.testing.assert_allclose(_np(o32), _np(eds.overlap(p, q)), rtol=1e-5)
    np.testing.assert_allclose(
        _np(eds.log_overlap(p32, q32)), _np(eds.log_overlap(p, q)), rtol=1e-5, atol=1e-5
    )
    walls = _boxes(d, True)
    w32 = eds.wall_mass(p32, walls)
    assert w32.dtype == torch.float32
    np.testing.assert_allclose(_np(w32), _np(eds.wall_mass(p, walls)), rtol=1e-4, atol=1e-5)


def test_float32_overlap_far_from_origin():
    """Agents metres from the origin with centimetre bandwidths keep float32 precision."""
    g = torch.Generator().manual_seed(0)
    x = 0.3 * torch.randn(1, 400, 2, generator=g, dtype=F64) + torch.tensor([5.0, 3.0])
    y = 0.3 * torch.randn(1, 400, 2, generator=g, dtype=F64) + torch.tensor([5.2, 3.0])
    p, q = eds.ParticlePreference(x, None, 0.01), eds.ParticlePreference(y, None, 0.01)
    ref = eds.overlap(p, q)
    got = eds.overlap(p.to(torch.float32), q.to(torch.float32)).double()
    assert float(((got - ref) / ref).abs().max()) < 1e-4


def _device_checks(p, q, device):
    walls = _boxes(p.d, True).to(device)
    for out in (
        eds.overlap(p, q),
        eds.log_overlap(p, q, 0.2),
        eds.wall_mass(p, walls),
        eds.wall_mass(p, eds.Walls(walls.cpu())),
    ):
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
    np.testing.assert_allclose(
        _np(eds.overlap(p, q)),
        _np(eds.overlap(p.to(device="cpu"), q.to(device="cpu"))),
        rtol=1e-10,
    )


# -- validation ---------------------------------------------------------------------------


def test_overlap_rejects_mismatched_spaces(make_pref):
    p = make_pref("gaussian", 2, T=2)
    with pytest.raises(ValueError, match="p and q"):
        eds.overlap(p, make_pref("gaussian", 2, T=3))
    with pytest.raises(ValueError, match="p and q"):
        eds.overlap(p, make_pref("particles", 3, T=2))
    with pytest.raises(ValueError, match="dtype"):
        eds.log_overlap(p, make_pref("mixture", 2, torch.float32, T=2))


def test_probability_conversions_take_numpy_arrays():
    """A NumPy array of overlaps (as a notebook builds them) converts like a tensor, keeping
    its type and shape; an array of strings is refused."""
    ov = np.array([[1e-3, 2e-3], [0.5, 0.0]])
    p = eds.overlap_to_probability(ov, 0.6)
    assert isinstance(p, np.ndarray) and p.shape == ov.shape
    np.testing.assert_allclose(p, eds.overlap_to_probability(torch.as_tensor(ov), 0.6).numpy())
    np.testing.assert_allclose(eds.probability_to_overlap(p, 0.6), ov)
    with pytest.raises(TypeError, match="overlap_value"):
        eds.overlap_to_probability(np.array(["a"]), 0.6)
