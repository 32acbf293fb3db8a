"""The 2-D box mass from the corner CDFs (:func:`~ergodic_dso.measures._gauss2.bvn2_forward`,
its numba twin :mod:`~ergodic_dso.measures._bvn2_numba`) against adaptive quadrature.

* the mass of every (point, cell) pair equals ``int_A0^B0 phi(x) [Phi((B1 - rho x) / r) -
  Phi((A1 - rho x) / r)] dx`` (SciPy's ``quad``, ``r = sqrt(1 - rho^2)``) to ``1e-14``
  absolute, for correlations below ``RHO_LIMIT`` and above it up to ``|rho| = 0.99999``,
  points inside, at the edge of and far from the cells, boxes along the diagonal and the
  anti-diagonal (where the high-correlation integrand is sharpest), and on either side of
  the three switches (``|rho|`` = 0.3, 0.75 and ``RHO_LIMIT``);
* the partials equal central differences of the mass, on either side of ``RHO_LIMIT``;
* the NumPy, torch (autograd through :class:`~ergodic_dso.measures._gauss2.Bvn2`) and
  numba paths agree to round-off;
* ``rho = 0`` gives the product of the axes' CDF differences, and its gradient in ``l1``
  (the correlation's direction) is the exact one, not zero;
* no mass is negative; float32 inputs stay float32 within float32's round-off.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import integrate
from scipy.special import ndtr

from ergodic_dso.measures._boxes import RHO_LIMIT, box_mass_iso, skip_threshold
from ergodic_dso.measures._gauss2 import Bvn2, bvn2_backward, bvn2_forward
from ergodic_dso.measures._ops import NumpyOps, TorchOps
from ergodic_dso.measures.walls import wall_mass

CELLS = np.array(
    [
        [[-1.0, -0.4], [-0.2, 0.3]],
        [[0.1, -2.0], [0.6, -0.5]],
        [[0.8, 0.2], [3.0, 0.9]],
        [[-7.3, -5.3], [-5.7, 5.3]],  # a tall wall, far from most points
    ]
)


def _pairs(n: int, seed: int, rho_max: float = RHO_LIMIT):
    """``n`` random points paired with every cell: ``m0 .. l2 (n R,)`` and cells ``(n R, 2,
    2)``, correlations spread over ``(-rho_max, rho_max)``."""
    g = np.random.default_rng(seed)
    m0 = g.uniform(-2.0, 3.0, n)
    m1 = g.uniform(-2.5, 1.5, n)
    l0 = np.exp(g.uniform(-2.5, 0.0, n))
    s1 = np.exp(g.uniform(-2.5, 0.0, n))
    rho = g.uniform(-rho_max, rho_max, n)
    l1, l2 = rho * s1, np.sqrt(1 - rho * rho) * s1
    R = CELLS.shape[0]
    rep = [np.repeat(a, R) for a in (m0, m1, l0, l1, l2)]
    return (*rep, np.tile(CELLS, (n, 1, 1)))


def _diff(a, b):
    """``Phi(b) - Phi(a)`` on the side of the origin that avoids cancellation."""
    return np.where(a > 0, ndtr(-a) - ndtr(-b), ndtr(b) - ndtr(a))


def _quad_mass(m0, m1, l0, l1, l2, c) -> float:
    s1 = np.hypot(l1, l2)
    rho = l1 / s1
    r = np.sqrt(1 - rho * rho)
    A0, B0 = (c[0, 0] - m0) / l0, (c[1, 0] - m0) / l0
    A1, B1 = (c[0, 1] - m1) / s1, (c[1, 1] - m1) / s1
    lo, hi = max(A0, -40.0), min(B0, 40.0)
    if lo >= hi:
        return 0.0

    def f(x):
        a, b = (A1 - rho * x) / r, (B1 - rho * x) / r
        return np.exp(-0.5 * x * x) / np.sqrt(2 * np.pi) * _diff(a, b)

    # the integrand's steps lie where the conditional bounds cross zero: break there
    points = [p for p in (A1 / rho, B1 / rho) if lo < p < hi] if rho else []
    val, _ = integrate.quad(f, lo, hi, points=points or None, epsabs=1e-16, epsrel=1e-13,
                            limit=400)
    return val


@pytest.mark.parametrize("seed", [0, 1])
def test_corner_mass_equals_quadrature(seed):
    args = _pairs(60, seed)
    mass, _ = bvn2_forward(NumpyOps, *args)
    want = np.array([_quad_mass(*(a[e] for a in args)) for e in range(mass.shape[0])])
    assert want.max() > 0.5 and ((want > 0) & (want < 1e-8)).sum() > 10
    np.testing.assert_allclose(mass, want, rtol=0, atol=1e-14)


@pytest.mark.parametrize("rho", [0.3, 0.75, -0.3, -0.75])
def test_corner_mass_is_continuous_across_the_rule_switches(rho):
    m0, m1, l0, l1, l2, c = _pairs(20, 7)
    s1 = np.hypot(l1, l2)
    out = []
    for r in (np.nextafter(rho, 0.0), rho):  # either side of the switch
        e1, e2 = r * s1, np.sqrt(1 - r * r) * s1
        out.append(bvn2_forward(NumpyOps, m0, m1, l0, e1, e2, c)[0])
        want = np.array([_quad_mass(m0[k], m1[k], l0[k], e1[k], e2[k], c[k])
                         for k in range(m0.shape[0])])
        np.testing.assert_allclose(out[-1], want, rtol=0, atol=1e-14)
    np.testing.assert_allclose(out[0], out[1], rtol=0, atol=1e-14)


def test_uncorrelated_mass_is_the_product_and_its_l1_gradient_is_exact():
    m0, m1, l0, _, l2, c = _pairs(30, 3)
    l1 = np.zeros_like(m0)
    mass, saved = bvn2_forward(NumpyOps, m0, m1, l0, l1, l2, c)
    p0 = _diff((c[:, 0, 0] - m0) / l0, (c[:, 1, 0] - m0) / l0)
    p1 = _diff((c[:, 0, 1] - m1) / l2, (c[:, 1, 1] - m1) / l2)
    np.testing.assert_array_equal(mass, p0 * p1)
    g_l1 = bvn2_backward(NumpyOps, saved, np.ones_like(mass))[3]
    h = 1e-6
    fd = (bvn2_forward(NumpyOps, m0, m1, l0, l1 + h, l2, c)[0]
          - bvn2_forward(NumpyOps, m0, m1, l0, l1 - h, l2, c)[0]) / (2 * h)
    assert np.abs(fd).max() > 1e-2  # the mass does move with the correlation
    np.testing.assert_allclose(g_l1, fd, rtol=0, atol=1e-8)


def _high_boxes(n: int, seed: int):
    """Standard-unit boxes and correlations ``0.925 <= |rho| <= 0.99999``: random ones, and
    boxes along the diagonal (``rho > 0``) and the anti-diagonal (``rho < 0``), where the
    integrand of the tail integral is sharpest."""
    g = np.random.default_rng(seed)
    out = []
    for i in range(n):
        rho = g.choice([-1.0, 1.0]) * g.uniform(RHO_LIMIT, 0.99999)
        A0 = g.uniform(-4, 4)
        B0 = A0 + g.exponential(1.5)
        A1 = g.uniform(-4, 4)
        B1 = A1 + g.exponential(1.5)
        if i % 3 == 1:
            A1, B1 = (A0 + g.normal(0, 1e-3), B0 + g.normal(0, 1e-6)) if rho > 0 else (
                -B0 + g.normal(0, 1e-4), -A0)
        if A1 > B1:
            A1, B1 = B1, A1
        out.append((A0, B0, A1, B1, rho))
    return np.array(out)


def _as_points(boxes):
    """A point and cell per standard-unit box (``m = 0``, ``s0 = s1 = 1``)."""
    A0, B0, A1, B1, rho = boxes.T
    z = np.zeros_like(A0)
    c = np.stack([np.stack([A0, A1], -1), np.stack([B0, B1], -1)], 1)
    return z, z.copy(), np.ones_like(z), rho, np.sqrt(1 - rho * rho), c


def test_high_correlation_mass_equals_quadrature():
    args = _as_points(_high_boxes(150, 11))
    mass, _ = bvn2_forward(NumpyOps, *args)
    want = np.array([_quad_mass(*(a[e] for a in args)) for e in range(mass.shape[0])])
    assert want.max() > 0.5 and (want < 1e-6).sum() > 10
    np.testing.assert_allclose(mass, want, rtol=0, atol=1e-14)


def test_mass_is_continuous_across_the_limit():
    m0, m1, l0, l1, l2, c = _pairs(20, 12)
    s1 = np.hypot(l1, l2)
    for sign in (1.0, -1.0):
        out = []
        for r in (np.nextafter(RHO_LIMIT, 0.0), RHO_LIMIT):
            e1, e2 = sign * r * s1, np.sqrt(1 - r * r) * s1
            out.append(bvn2_forward(NumpyOps, m0, m1, l0, e1, e2, c)[0])
        np.testing.assert_allclose(out[0], out[1], rtol=0, atol=1e-14)


@pytest.mark.parametrize("rho_range", [(-RHO_LIMIT, RHO_LIMIT), (RHO_LIMIT, 0.999)],
                         ids=["corner-rules", "tail-integral"])
def test_partials_equal_central_differences_either_side_of_the_limit(rho_range):
    g = np.random.default_rng(13)
    args = list(_pairs(40, 14))
    s1 = np.hypot(args[3], args[4])
    rho = g.choice([-1.0, 1.0], s1.shape) * g.uniform(*rho_range, s1.shape)
    args[3], args[4] = rho * s1, np.sqrt(1 - rho * rho) * s1
    mass, saved = bvn2_forward(NumpyOps, *args)
    w = np.linspace(0.5, 1.5, mass.shape[0])
    jac = bvn2_backward(NumpyOps, saved, w)
    h = 1e-7
    for k in range(5):
        up = [a.copy() for a in args]
        dn = [a.copy() for a in args]
        up[k] += h
        dn[k] -= h
        fd = w * (bvn2_forward(NumpyOps, *up)[0] - bvn2_forward(NumpyOps, *dn)[0]) / (2 * h)
        np.testing.assert_allclose(jac[k], fd, rtol=0, atol=1e-7 * max(1.0, abs(fd).max()))


def test_masses_are_never_negative():
    # far, thin and corner-grazing boxes, where the four corners nearly cancel
    g = np.random.default_rng(15)
    n = 4000
    A0 = g.uniform(-12, 12, n)
    B0 = A0 + 10.0 ** g.uniform(-6, 1, n)
    A1 = g.uniform(-12, 12, n)
    B1 = A1 + 10.0 ** g.uniform(-6, 1, n)
    rho = g.uniform(-0.9999, 0.9999, n)
    mass, _ = bvn2_forward(NumpyOps, *_as_points(np.stack([A0, B0, A1, B1, rho], -1)))
    assert (mass >= 0).all()


def test_torch_path_and_autograd():
    args = _pairs(60, 16, rho_max=0.999)
    want, saved = bvn2_forward(NumpyOps, *args)
    assert (np.abs(args[3] / np.hypot(args[3], args[4])) >= RHO_LIMIT).sum() > 5
    g = np.linspace(0.5, 1.5, want.shape[0])
    want_g = bvn2_backward(NumpyOps, saved, g)
    t = [torch.tensor(a, dtype=torch.float64, requires_grad=True) for a in args[:5]]
    got = Bvn2.apply(*t, torch.tensor(args[5]))
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=0, atol=1e-15)
    got.backward(torch.tensor(g))
    for a, b in zip(t, want_g, strict=True):
        np.testing.assert_allclose(a.grad.numpy(), b, rtol=0, atol=1e-13)
    tm, _ = bvn2_forward(TorchOps, *(x.detach() for x in t), torch.tensor(args[5]))
    np.testing.assert_allclose(tm.numpy(), want, rtol=0, atol=1e-15)


def test_wall_mass_of_a_correlated_preference_is_exact():
    import ergodic_dso as eds

    T = 4
    means = torch.tensor([[-0.6, 0.1], [-0.3, -0.2], [0.0, 0.0], [0.7, 0.5]], dtype=torch.float64)
    for c01 in (0.07, -0.088):  # rho 0.78 and -0.98
        cov = torch.tensor([[[0.09, c01], [c01, 0.09]]], dtype=torch.float64).expand(T, 2, 2)
        p = eds.GaussianPreference(means, cov)
        got = wall_mass(p, torch.tensor(CELLS[:3]))
        l0 = np.sqrt(0.09)
        l1 = c01 / l0
        l2 = np.sqrt(0.09 - l1 * l1)
        want = [sum(_quad_mass(float(m[0]), float(m[1]), l0, l1, l2, c) for c in CELLS[:3])
                for m in means]
        np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=1e-14)


numba = pytest.importorskip("numba")


def test_numba_twin_equals_the_array_kernels():
    from ergodic_dso.measures import _bvn2_numba as B

    g = np.random.default_rng(8)
    n = 300
    m0, m1 = g.uniform(-2.0, 3.0, n), g.uniform(-2.5, 1.5, n)
    l0 = np.exp(g.uniform(-2.5, 0.0, n))
    s1 = np.exp(g.uniform(-2.5, 0.0, n))
    rho = g.uniform(-0.999, 0.999, n)
    rho[::3] = 0.0  # uncorrelated points (l1 = 0): the kernel's shortcut, P0 P1
    l1, l2 = rho * s1, np.sqrt(1 - rho * rho) * s1
    thr = skip_threshold(np.float64)
    got, jac = B.walls(m0, m1, l0, l1, l2, CELLS, thr)
    # the shortcut against the general corner CDFs just off it (rho = 1e-13)
    near, near_jac = B.walls(m0[::3], m1[::3], l0[::3], 1e-13 * s1[::3], s1[::3], CELLS, thr)
    np.testing.assert_allclose(got[::3], near, rtol=0, atol=1e-12)
    np.testing.assert_allclose(jac[::3], near_jac, rtol=0, atol=1e-10)
    # the array kernels on every (point, cell) pair, summed per point
    R = CELLS.shape[0]
    args = [np.repeat(a, R) for a in (m0, m1, l0, l1, l2)]
    mass, saved = bvn2_forward(NumpyOps, *args, np.tile(CELLS, (n, 1, 1)))
    parts = bvn2_backward(NumpyOps, saved, np.ones_like(mass))
    np.testing.assert_allclose(got, mass.reshape(n, R).sum(1), rtol=0, atol=1e-14)
    want_jac = np.stack([q.reshape(n, R).sum(1) for q in parts], -1)
    np.testing.assert_allclose(jac, want_jac, rtol=0, atol=1e-12 * max(1.0, abs(want_jac).max()))
    # float32 in, float32 out
    g32, j32 = B.walls(*(a.astype(np.float32) for a in (m0, m1, l0, l1, l2)),
                       CELLS.astype(np.float32), skip_threshold(np.float32))
    assert g32.dtype == np.float32 and j32.dtype == np.float32
    np.testing.assert_allclose(g32, got, rtol=0, atol=1e-6)


def test_axis_mass_shortcuts_give_the_two_cdf_difference_to_the_bit():
    """An interval with one end beyond 9.5 deviations and the other within 3 of the far
    side costs one CDF: the left-out one is below half an ulp of the kept one, so the
    difference is the kept CDF exactly (the shortcuts of ``axis_mass``)."""
    from ergodic_dso.measures import _bvn2_numba as B

    g = np.random.default_rng(12)
    ends = np.concatenate([g.uniform(-40.0, 40.0, 4000), [-9.5, -3.0, 3.0, 9.5, 0.0],
                           np.nextafter(np.array([-9.5, -3.0, 3.0, 9.5]), 0.0)])
    a = g.choice(ends, 20000)
    b = a + np.abs(g.choice(ends, 20000))
    zf = float(np.sqrt(2.0 * B.NEGLIGIBLE))

    def reference(lo, hi):  # _ndtr_diff's formula, on SciPy's CDF
        if lo <= -zf and hi >= zf:
            return 1.0
        return ndtr(-lo) - ndtr(-hi) if lo > 0.0 else ndtr(hi) - ndtr(lo)

    got = np.array([B.axis_mass(lo, hi, zf) for lo, hi in zip(a, b, strict=True)])
    want = np.array([reference(lo, hi) for lo, hi in zip(a, b, strict=True)])
    assert ((a <= -9.5) & (b >= -3.0)).sum() > 1000 and ((b >= 9.5) & (a <= 3.0)).sum() > 1000
    assert np.array_equal(got, want)


def test_box_mass_into_a_kept_work_array_equals_box_mass():
    from ergodic_dso.measures import _bvn2_numba as B

    g = np.random.default_rng(13)
    nodes = np.full((2, B.MAX_NODES), np.nan)  # stale values must not leak into a call
    thr = skip_threshold(np.float64)
    for _ in range(200):
        m0, m1 = g.uniform(-2.0, 3.0, 2)
        l0, s1 = np.exp(g.uniform(-2.5, 0.0, 2))
        rho = g.choice([0.0, g.uniform(-0.99, 0.99)])
        j0, j1 = np.empty(5), np.empty(5)
        want = B.box_mass(m0, m1, l0, rho * s1, np.sqrt(1 - rho * rho) * s1, CELLS, thr, j0)
        got = B.box_mass_into(m0, m1, l0, rho * s1, np.sqrt(1 - rho * rho) * s1, CELLS, thr,
                              j1, B.NEGLIGIBLE, nodes)
        assert got == want and np.array_equal(j0, j1)


def test_stacked_cells_give_the_sum_of_each_cell_alone_to_the_bit():
    """Two cells one above the other (a wall cut around a door) share their first axis's
    interval, whose mass and edge densities the kernel keeps from one to the next: the
    mass and the partials summed over the cells (in ``m0``, ``m1``, ``l0``) are, to the
    bit, those of each cell computed alone; the spread's other partials, which combine
    the sums, to round-off."""
    from ergodic_dso.measures import _bvn2_numba as B

    door = np.array([[[-0.4, -3.7], [0.4, -0.6]], [[-0.4, 0.6], [0.4, 5.3]]])
    # and a cell of another column between them (what is kept must not carry over)
    apart = np.stack([door[0], [[0.6, -0.3], [1.2, 0.3]], door[1]])
    g = np.random.default_rng(14)
    thr = skip_threshold(np.float64)
    for cells in (door, apart):
        for _ in range(300):
            m0, m1 = g.uniform(-1.5, 1.5), g.uniform(-1.0, 1.0)
            l0, s1 = np.exp(g.uniform(-2.5, -0.5, 2))
            rho = g.choice([0.0, g.uniform(-0.9, 0.9)])
            args = (m0, m1, l0, rho * s1, np.sqrt(1 - rho * rho) * s1)
            jac = np.empty(5)
            mass = B.box_mass(*args, cells, thr, jac)
            parts = [np.empty(5) for _ in cells]
            alone = [B.box_mass(*args, cells[r:r + 1], thr, parts[r]) for r in range(len(cells))]
            assert mass == sum(alone)
            assert np.array_equal(jac[:3], sum(p[:3] for p in parts))
            np.testing.assert_allclose(jac[3:], sum(p[3:] for p in parts), rtol=1e-13,
                                       atol=1e-15)


def test_a_correlation_that_rounds_to_one_gives_finite_values():
    # l2 below 1e-8 l1: rho = l1 / sqrt(l1^2 + l2^2) is exactly 1 in float64
    m0, m1, l0, _, _, c = _pairs(10, 17)
    l1 = np.full_like(m0, 0.3)
    l2 = np.full_like(m0, 1e-10)
    assert (l1 / np.hypot(l1, l2) == 1.0).all()
    mass, saved = bvn2_forward(NumpyOps, m0, m1, l0, l1, l2, c)
    parts = bvn2_backward(NumpyOps, saved, np.ones_like(mass))
    assert np.isfinite(mass).all() and all(np.isfinite(q).all() for q in parts)
    # the limit: the box's mass on the line through the mean (rho = 1, s1 = l1)
    want = np.array([_quad_mass(m0[k], m1[k], l0[k], 0.3, 1e-7, c[k]) for k in range(m0.shape[0])])
    np.testing.assert_allclose(mass, want, rtol=0, atol=1e-6)
    pytest.importorskip("numba")
    from ergodic_dso.measures import _bvn2_numba as B

    got, jac = B.walls(m0[::4], m1[::4], l0[::4], l1[::4], l2[::4], CELLS, 0.0)
    assert np.isfinite(got).all() and np.isfinite(jac).all()


@pytest.mark.parametrize("rho_max", [RHO_LIMIT, 0.999])
def test_negligible_terms_left_out_stay_below_their_bound(rho_max):
    """The compiled mass leaves out corners, edges and cells bounded by ``exp(-Q)``
    (``_bvn2_numba``, "Negligible terms"): against the same kernel keeping every term, a mass
    moves by at most ``exp(-Q)`` per cell and a partial by at most ``10 exp(-Q)`` per cell
    over the smaller deviation; a point with nothing beyond the bounds gets the same bits."""
    pytest.importorskip("numba")
    from ergodic_dso.measures import _bvn2_numba as B

    g = np.random.default_rng(21)
    n = 400
    # points spread over the cells and up to 12 deviations from them, narrow and wide
    m0, m1 = g.uniform(-9.0, 4.0, n), g.uniform(-4.0, 3.0, n)
    l0 = np.exp(g.uniform(-3.0, 0.0, n))
    s1 = np.exp(g.uniform(-3.0, 0.0, n))
    rho = g.uniform(-rho_max, rho_max, n)
    l1, l2 = rho * s1, np.sqrt(1 - rho * rho) * s1
    thr = skip_threshold(np.float64)
    q = B.NEGLIGIBLE
    kept, kept_jac = B.walls(m0, m1, l0, l1, l2, CELLS, thr, neglect=np.inf)
    got, jac = B.walls(m0, m1, l0, l1, l2, CELLS, thr)
    R = CELLS.shape[0]
    bound = R * np.exp(-q)
    dm = np.abs(got - kept)
    dj = np.abs(jac - kept_jac) * np.minimum(l0, s1)[:, None]
    moved = (dm > 0) | (dj > 0).any(1)
    # the rule is in effect (terms left out move some points), and stays within its bound
    assert moved.sum() > 20 and (~moved).sum() > 20
    assert dm.max() <= bound, dm.max() / bound
    assert dj.max() <= 10 * bound, dj.max() / bound
    # the masses that matter are the same to the last bits
    big = kept > 1e-3
    assert big.sum() > 20
    np.testing.assert_allclose(got[big], kept[big], rtol=4e-16, atol=0)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_iso_masses_equal_the_product_of_axis_cdfs(d):
    """The compiled isotropic masses (the trajectory solver's particle wall masses) against
    the product of SciPy's axis CDF differences, summed over the cells, to 1e-15: points
    inside, at the edge of and many deviations from the cells (where cells are left out
    and wide intervals count 1)."""
    K = pytest.importorskip("ergodic_dso.measures._bvn2_numba")
    rng = np.random.default_rng(d)
    lo = rng.uniform(-3.0, 2.0, (6, d))
    cells = np.stack([lo, lo + rng.uniform(0.05, 4.0, (6, d))], 1)  # (R, 2, d)
    cells[0, 0, 0], cells[0, 1, 0] = -50.0, 50.0  # an axis interval wider than 9 deviations
    m = rng.uniform(-6.0, 6.0, (300, d))
    m[:6] = cells[:, 0]  # on corners
    m[-6:] = 80.0  # beyond every cell
    s = rng.uniform(0.02, 1.5, 300)
    got = K.iso_masses(m, s, cells, np.sqrt(2.0 * K.NEGLIGIBLE))
    a = (cells[None, :, 0] - m[:, None]) / s[:, None, None]
    b = (cells[None, :, 1] - m[:, None]) / s[:, None, None]
    want = np.where(a > 0, ndtr(-a) - ndtr(-b), ndtr(b) - ndtr(a)).prod(-1).sum(-1)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    assert (got > 0.5).any() and (got == 0.0).any()  # (both kinds of point were drawn)
    torch_mass = box_mass_iso(torch.from_numpy(m), torch.from_numpy(s), torch.from_numpy(cells))
    np.testing.assert_allclose(got, torch_mass.numpy(), rtol=0, atol=1e-15)
