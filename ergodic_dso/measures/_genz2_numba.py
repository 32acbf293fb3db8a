"""numba twin of the 2-D Genz wall mass (:mod:`ergodic_dso.measures._gauss2`) with its
Jacobian, in one sweep.

For every point ``b`` (``N(m_b, L_b L_b^T)``, ``L = [[l0, 0], [l1, l2]]``) and every cell
``r`` that can carry mass (the test of :func:`~ergodic_dso.measures._boxes.active_cells`:
the smaller marginal mass above ``eps^2``), :func:`mass_jacobian` adds the cubature of
:func:`~ergodic_dso.measures._gauss2.genz2_forward` to the point's mass and the formulas of
:func:`~ergodic_dso.measures._gauss2.genz2_backward` (with an upstream gradient of one) to its
five partial derivatives ``d / d (m0, m1, l0, l1, l2)``. The mass is linear in its upstream
gradient, so a vector-Jacobian product is then ``g[b] * jac[b]``: nothing of the ``(pairs,
nodes)`` intermediates is stored.

The normal CDF and its inverse are SciPy's own (``scipy.special.cython_special``, called
through their C entry points), the functions :class:`~ergodic_dso.measures._ops.NumpyOps`
uses; the arithmetic is in float64 whatever the input dtype (the clamp of the CDF values
uses the input dtype's ``eps``, as the array path does). The sums over nodes run in node
order; the array path's matrix products may add in another order, so the two agree to
round-off (``tests/measures/test_genz2_numba.py``).

Imported only where numba is installed (:func:`ergodic_dso.measures._gauss2.fused_walls`).
"""

from __future__ import annotations

import math

import llvmlite.binding as _llvm
import numpy as np
from numba import njit, types
from numba.extending import get_cython_function_address

# SciPy's double ndtr(double, int skip_dispatch) and ndtri, bound by symbol name (so that
# the compiled kernels can be cached: the address is resolved when they are loaded)
for _name, _entry in (("ergodic_dso_ndtr", "__pyx_fuse_1ndtr"), ("ergodic_dso_ndtri", "ndtri")):
    _llvm.add_symbol(_name, get_cython_function_address("scipy.special.cython_special", _entry))
_ndtr = types.ExternalFunction("ergodic_dso_ndtr", types.float64(types.float64, types.intc))
_ndtri = types.ExternalFunction("ergodic_dso_ndtri", types.float64(types.float64, types.intc))

_C = 1.0 / math.sqrt(2.0 * math.pi)


@njit(cache=True, error_model="numpy")
def _ndtr_diff(a: float, b: float) -> float:
    """``Phi(b) - Phi(a)`` on the side of the origin that avoids cancellation."""
    if a > 0.0:
        return _ndtr(-a, 0) - _ndtr(-b, 0)
    return _ndtr(b, 0) - _ndtr(a, 0)


@njit(cache=True, error_model="numpy")
def point_mass(mb0, mb1, e0, e1, e2, cells, u, w, eps, threshold, jac):
    """The mass of ``N((mb0, mb1), L L^T)``, ``L = [[e0, 0], [e1, e2]]``, in the union of
    ``cells (R, 2, 2)`` (``cells[r, 0]`` the lower, ``cells[r, 1]`` the upper corner), and
    its partials ``d / d (m0, m1, l0, l1, l2)`` written into ``jac (5,)``.

    Per cell that can carry mass (both marginal masses above ``threshold``), with ``P0 =
    Phi(b0) - Phi(a0)``, ``z_q = Phi^{-1}(Phi(a0) + u_q P0)`` (the CDF value clamped to
    ``[eps, 1 - eps]``), ``alpha_q, beta_q = (lo1 | hi1 - m1 - l1 z_q) / l2``: the mass ``P0
    sum_q w_q [Phi(beta_q) - Phi(alpha_q)]`` (Gauss-Legendre nodes ``u`` and weights ``w``
    on ``[0, 1]``) and the partials of :class:`~ergodic_dso.measures._gauss2.Genz2`.
    """
    R = cells.shape[0]
    Qn = u.shape[0]
    s1 = math.sqrt(e1 * e1 + e2 * e2)
    il0 = 1.0 / e0
    il2 = 1.0 / e2
    tot = g_m0 = g_m1 = g_l0 = g_l1 = g_l2 = 0.0
    for r in range(R):
        lo0, lo1 = cells[r, 0, 0], cells[r, 0, 1]
        hi0, hi1 = cells[r, 1, 0], cells[r, 1, 1]
        # the (point, cell) pair carries mass only if both marginal masses can
        p0 = _ndtr_diff((lo0 - mb0) / e0, (hi0 - mb0) / e0)
        p1 = _ndtr_diff((lo1 - mb1) / s1, (hi1 - mb1) / s1)
        if not min(p0, p1) > threshold:
            continue
        a0 = (lo0 - mb0) / e0
        b0 = (hi0 - mb0) / e0
        P0 = _ndtr_diff(a0, b0)
        pa = _ndtr(a0, 0)
        Q = Sd = Szd = Se = Ka = Kb = 0.0
        for q in range(Qn):
            uq, wq = u[q], w[q]
            p = pa + uq * P0
            inside = p > eps and p < 1.0 - eps
            z = _ndtri(min(max(p, eps), 1.0 - eps), 0)
            shift = e1 * z
            al = ((lo1 - mb1) - shift) * il2
            be = ((hi1 - mb1) - shift) * il2
            Q += wq * _ndtr_diff(al, be)
            ph_al = _C * math.exp(-0.5 * al * al)
            ph_be = _C * math.exp(-0.5 * be * be)
            delta = ph_be - ph_al
            Sd += wq * delta
            Szd += wq * z * delta
            Se += wq * (be * ph_be - al * ph_al)
            if inside:
                rq = wq * delta * math.exp(0.5 * z * z) / _C
                Ka += rq * (1.0 - uq)
                Kb += rq * uq
        tot += P0 * Q
        g_m1 -= P0 * Sd * il2
        g_l1 -= P0 * Szd * il2
        g_l2 -= P0 * Se * il2
        k = P0 * e1 * il2
        g_a0 = -_C * math.exp(-0.5 * a0 * a0) * (Q + k * Ka)
        g_b0 = _C * math.exp(-0.5 * b0 * b0) * (Q - k * Kb)
        g_m0 -= (g_a0 + g_b0) * il0
        g_l0 -= (g_a0 * a0 + g_b0 * b0) * il0
    jac[0] = g_m0
    jac[1] = g_m1
    jac[2] = g_l0
    jac[3] = g_l1
    jac[4] = g_l2
    return tot


@njit(cache=True, error_model="numpy")
def mass_jacobian(m0, m1, l0, l1, l2, cells, u, w, eps, threshold, mass, jac):
    """:func:`point_mass` of every point ``b``: ``m0, m1, l0, l1, l2 (B,)`` float64, into
    ``mass (B,)`` and ``jac (B, 5)``."""
    for b in range(m0.shape[0]):
        mass[b] = point_mass(m0[b], m1[b], l0[b], l1[b], l2[b], cells, u, w, eps, threshold,
                             jac[b])


def walls(m0, m1, l0, l1, l2, cells, u, w, eps: float, threshold: float):
    """:func:`mass_jacobian` on NumPy arrays of any float dtype: returns ``mass (B,)`` and
    ``jac (B, 5)`` in the input dtype."""
    dtype = m0.dtype
    f = [np.ascontiguousarray(a, dtype=np.float64) for a in (m0, m1, l0, l1, l2)]
    B = f[0].shape[0]
    mass = np.empty(B)
    jac = np.empty((B, 5))
    mass_jacobian(
        *f,
        np.ascontiguousarray(cells, dtype=np.float64),
        np.ascontiguousarray(u, dtype=np.float64),
        np.ascontiguousarray(w, dtype=np.float64),
        float(eps),
        float(threshold),
        mass,
        jac,
    )
    if dtype != np.float64:
        return mass.astype(dtype), jac.astype(dtype)
    return mass, jac
