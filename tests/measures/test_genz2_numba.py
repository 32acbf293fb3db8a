"""The compiled 2-D wall mass (:mod:`ergodic_dso.measures._genz2_numba`) against the array
cubature it twins (:func:`~ergodic_dso.measures._gauss2.genz2_forward` and its backward),
an exact diagonal case and central differences.

* values and the five partials equal the array kernels' (run on every (point, cell) pair
  that :func:`~ergodic_dso.measures._boxes.active_cells` keeps, the gradient with an upstream
  weight of one per pair) to ``1e-13`` in float64, on correlated covariances, points inside,
  at the edge of and far from the cells;
* with ``l1 = 0`` the cubature is exact: the product of the two axes' CDF differences;
* the partials equal central differences of the compiled mass (``1e-7``);
* float32 inputs come back in float32 within float32's round-off of the float64 answer.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.special import ndtr

from ergodic_dso.measures._boxes import active_cells, legendre, skip_threshold
from ergodic_dso.measures._gauss2 import genz2_backward, genz2_forward
from ergodic_dso.measures._ops import NumpyOps

pytest.importorskip("numba")
from ergodic_dso.measures import _genz2_numba as G  # noqa: E402

CELLS = np.array(
    [
        [[-1.0, -0.4], [-0.2, 0.3]],
        [[0.1, -2.0], [0.6, -0.5]],
        [[0.8, 0.2], [3.0, 0.9]],
    ]
)


def _points(n: int, seed: int) -> tuple[np.ndarray, ...]:
    g = np.random.default_rng(seed)
    m0 = g.uniform(-1.5, 2.5, n)
    m1 = g.uniform(-2.5, 1.5, n)
    l0 = np.exp(g.uniform(-2.5, 0.0, n))
    l1 = g.normal(0.0, 0.3, n)
    l2 = np.exp(g.uniform(-2.5, 0.0, n))
    return m0, m1, l0, l1, l2


def _array_path(m0, m1, l0, l1, l2, cells, nodes=24):
    """Masses and partials per point by the array kernels (float64)."""
    u, w = (t.numpy() for t in legendre(nodes, torch.float64, torch.device("cpu")))
    B, R = m0.shape[0], cells.shape[0]
    std = np.stack([l0, np.sqrt(l1 * l1 + l2 * l2)], -1)
    act = active_cells(np.stack([m0, m1], -1), std, cells, NumpyOps)
    b, r = act // R, act % R
    mass, saved = genz2_forward(NumpyOps, m0[b], m1[b], l0[b], l1[b], l2[b], cells[r], u, w)
    parts = genz2_backward(NumpyOps, saved, np.ones_like(mass))
    out = np.zeros(B)
    np.add.at(out, b, mass)
    jac = np.zeros((B, 5))
    for k, q in enumerate(parts):
        np.add.at(jac[:, k], b, q)
    return out, jac, u, w


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_mass_and_partials_equal_the_array_kernels(seed):
    pts = _points(200, seed)
    want, want_jac, u, w = _array_path(*pts, CELLS)
    got, jac = G.walls(*pts, CELLS, u, w, np.finfo(np.float64).eps, skip_threshold(np.float64))
    assert want.max() > 0.5 and (want < 1e-6).sum() > 10  # inside, at the edge and far away
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
    np.testing.assert_allclose(jac, want_jac, rtol=0, atol=1e-13 * max(1.0, abs(want_jac).max()))


def test_uncorrelated_mass_is_the_product_of_the_axes():
    m0, m1, l0, _, l2 = _points(100, 3)
    l1 = np.zeros_like(m0)
    u, w = (t.numpy() for t in legendre(24, torch.float64, torch.device("cpu")))
    got, _ = G.walls(m0, m1, l0, l1, l2, CELLS, u, w, np.finfo(np.float64).eps, 0.0)
    exact = np.zeros_like(m0)
    for (a0, a1), (b0, b1) in CELLS:
        exact += (ndtr((b0 - m0) / l0) - ndtr((a0 - m0) / l0)) * (
            ndtr((b1 - m1) / l2) - ndtr((a1 - m1) / l2)
        )
    np.testing.assert_allclose(got, exact, rtol=0, atol=1e-14)


def test_partials_equal_central_differences():
    pts = list(_points(40, 4))
    u, w = (t.numpy() for t in legendre(24, torch.float64, torch.device("cpu")))
    eps = np.finfo(np.float64).eps

    def mass(p):
        return G.walls(*p, CELLS, u, w, eps, 0.0)[0]

    _, jac = G.walls(*pts, CELLS, u, w, eps, 0.0)
    h = 1e-6
    for k in range(5):
        up = [p.copy() for p in pts]
        dn = [p.copy() for p in pts]
        up[k] += h
        dn[k] -= h
        fd = (mass(up) - mass(dn)) / (2 * h)
        np.testing.assert_allclose(jac[:, k], fd, rtol=0, atol=1e-7 * max(1.0, abs(fd).max()))


def test_float32_inputs():
    pts = _points(100, 5)
    u, w = (t.numpy() for t in legendre(24, torch.float32, torch.device("cpu")))
    p32 = [p.astype(np.float32) for p in pts]
    got, jac = G.walls(*p32, CELLS.astype(np.float32), u, w, np.finfo(np.float32).eps,
                       skip_threshold(np.float32))
    assert got.dtype == np.float32 and jac.dtype == np.float32
    want, _ = G.walls(*[p.astype(np.float64) for p in p32], CELLS, u.astype(np.float64),
                      w.astype(np.float64), np.finfo(np.float64).eps, 0.0)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
