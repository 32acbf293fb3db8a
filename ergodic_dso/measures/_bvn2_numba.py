"""The 2-D wall mass from the bivariate normal CDF at the cells' corners, with closed-form
partials, the twin of :func:`~ergodic_dso.measures._gauss2.bvn2_forward`: the compiled
evaluation of the Gaussian planning problem (:mod:`ergodic_dso.problem._fused2_numba`) calls
:func:`box_mass_terms` (the kernel of :func:`box_mass`), the NumPy path
(:func:`~ergodic_dso.measures._gauss2.fused_walls`) :func:`walls`.

For ``X ~ N(m, L L^T)``, ``L = [[l0, 0], [l1, l2]]``, write ``s0 = l0``, ``s1 = sqrt(l1^2 +
l2^2)`` (the marginal deviations) and ``rho = l1 / s1`` (the correlation). A cell ``[lo,
hi]`` in standard units is ``[A0, B0] x [A1, B1]`` (``A0 = (lo0 - m0) / s0``, ...), and its
mass is

    G = F(B0, B1) - F(A0, B1) - F(B0, A1) + F(A0, A1),

``F(h, k; rho) = P(Z0 <= h, Z1 <= k)`` for standard normals of correlation ``rho``. Since
``dF / drho`` is the bivariate density ``phi2(h, k; rho)`` (Plackett's identity), ``F(h, k;
rho) = Phi(h) Phi(k) + int_0^rho phi2(h, k; r) dr``, and with ``r = sin(theta)`` the integral
is ``(1 / 2 pi) int_0^{asin rho} exp((h k sin(theta) - (h^2 + k^2) / 2) / cos^2(theta))
dtheta`` (Drezner and Wesolowsky's form). The ``Phi(h) Phi(k)`` parts of the four corners sum
to the product of the two axes' CDF differences, so

    G = P0 P1 + asin(rho) / (4 pi) sum_corners +-1 sum_i w_i exp((h k s_i - (h^2 + k^2) / 2) c_i),

``s_i = sin(asin(rho) (1 + x_i) / 2)``, ``c_i = 1 / (1 - s_i^2)``, with the ``n``-point
Gauss-Legendre rule ``(x_i, w_i)`` on ``[-1, 1]``; ``n`` is 6 for ``|rho| < 0.3``, 12 for
``|rho| < 0.75`` and 20 for ``|rho| < 0.925`` (``RHO_LIMIT``), the rule choice of Genz (2004,
"Numerical computation of rectangular bivariate and trivariate normal and t probabilities",
Statistics and Computing 14), which keeps the absolute error near double precision.

For ``|rho| >= RHO_LIMIT`` that integrand peaks sharply near ``|r| = 1``; the integral runs
from the other end instead. For ``rho > 0``, ``F(h, k; rho) = Phi(min(h, k)) - I(h, k)`` with

    I(h, k) = int_rho^1 phi2(h, k; r) dr
            = (1 / 2 pi) int_0^a exp(-b^2 / (2 t^2) - h k / (1 + r)) / r dt,

``r = sqrt(1 - t^2)``, ``a = sqrt(1 - rho^2)``, ``b = h - k``; the four ``Phi(min)`` terms
sum to the mass of the box on the diagonal ``P(Z in [A0, B0] and [A1, B1])``. For ``rho <
0``, ``F(h, k; rho) = P(-k <= Z <= h) + I(h, -k)`` (``phi2(h, k; -r) = phi2(h, -k; r)``). The
integrand of ``I`` rises like ``exp(-b^2 / (2 t^2))`` from zero at ``t = 0``, sharply where
``|b|`` is small, so ``[0, a]`` is cut into the panels ``[a 2^-(j+1), a 2^-j]`` while ``a
2^-j > |b| / 9`` (below, the rise leaves less than ``exp(-40)``; at most 50 panels), each a
12-point Gauss-Legendre rule in ``log t``, and the rest ``[0, a 2^-J]`` one rule in ``t``.
Against adaptive quadrature this is within ``4e-16`` on random boxes with ``0.925 <= |rho|
<= 0.99999`` (``tests/measures/test_bvn2.py``).

The partials are those of the exact mass (not of the quadrature):

    dG / dB0 = phi(B0) [Phi((B1 - rho B0) / r) - Phi((A1 - rho B0) / r)],   r = sqrt(1 - rho^2)

(``- phi(A0) [...]`` at ``A0``, and the same with the axes swapped), ``dG / drho = sum_corners
+-1 phi2(h, k; rho)``, chained to ``(m0, m1, l0, l1, l2)`` through ``s0, s1, rho``. With ``rho
= 0`` (an axis-aligned spread, ``l1 = 0``) the mass is exactly ``P0 P1`` and the conditional
masses along the edges are the axis masses: :func:`box_mass` then leaves out the corner
sums and their nodes and reuses ``P0``, ``P1``, with the same numbers to the bit (about a
third of the work per reachable cell).

The cells a point can reach are picked by the test of
:func:`~ergodic_dso.measures._boxes.active_cells` (the smaller marginal mass above
``threshold``). Per reachable cell and ``|rho| < RHO_LIMIT`` this is at most 12 normal CDFs
and ``4 n + 8`` exponentials, where the 24-node Genz cubature this replaced took 24 inverse
CDFs, 53 CDFs and 72 exponentials.

**Negligible terms.** Most cells are walls far longer than a spread, so most corners and
edges lie many deviations away, where their terms are below the resolution of any wall
constraint. :func:`box_mass` leaves out a term when a bound on it is below ``exp(-Q)``
(``Q = NEGLIGIBLE = 42``, ``exp(-42) = 5.7e-19``; ``neglect = inf`` keeps every term), by
these bounds:

* a cell with an axis interval entirely beyond ``z = sqrt(2 Q) = 9.17`` standard units
  (``A_k >= z`` or ``B_k <= -z``) is left out: its mass is at most ``Phi(-z) = 2.4e-20``;
* an axis interval from below ``-z`` to beyond ``z`` has the CDF difference 1, what ``Phi(b)
  - Phi(a)`` rounds to in float64 there;
* below ``RHO_LIMIT``, a corner ``(h, k)`` with ``h^2 + k^2 >= 2 Q (1 + |rho|)`` is left out
  of both the corner sum and ``dG / drho``: every node's exponent ``(h k s_i - (h^2 + k^2) /
  2) c_i = -(h^2 - 2 s_i h k + k^2) / (2 (1 - s_i^2))`` is at most ``-(h^2 + k^2) / (2 (1 +
  |s_i|)) <= -Q`` (``|s_i| <= |rho|``), so the corner's share of the mass is at most
  ``|asin rho| / (4 pi) sum_i w_i exp(-Q) <= exp(-Q) / 4``, and its density ``phi2`` at most
  ``exp(-Q) / (2 pi sqrt(1 - RHO_LIMIT^2)) < 0.42 exp(-Q)``;
* an edge at ``A^2 >= 2 Q`` is left out of the partials: its density times a conditional
  mass is at most ``phi(A) < 0.4 exp(-Q)``, and ``|A| phi(A) < 3.7 exp(-Q)``.

So a mass moves by less than ``exp(-Q)`` per cell, a partial by less than ``10 exp(-Q)``
per cell over the deviation it is divided by: at a wall bound ``p_wall = 0.01``, a
constraint ``P(W) / p_wall - 1`` by less than ``6e-17`` per cell, below its own round-off.
Above ``RHO_LIMIT`` (rare) the first two rules apply. ``benchmarks/bench_gaussian_motion.py
--walls`` times the fused evaluation with and without these terms.

The normal CDF is SciPy's own (``scipy.special.cython_special``, called through its C entry
point), the function :class:`~ergodic_dso.measures._ops.NumpyOps` uses; the arithmetic is in
float64 whatever the input dtype.
"""

from __future__ import annotations

import math

import llvmlite.binding as _llvm
import numpy as np
from numba import njit, types
from numba.extending import get_cython_function_address

from ergodic_dso._numba_cache import drop_stale
from ergodic_dso.measures import _boxes
from ergodic_dso.measures._boxes import (
    MAX_PANELS,
    NEGLIGIBLE,
    RHO_LIMIT,
    RHO_MAX,
    corner_rules,
    tail_rule,
)

# the kernels below compile in the rules and constants of _boxes
drop_stale(__file__, [_boxes.__file__])

__all__ = [
    "MAX_NODES", "NEGLIGIBLE", "RHO_LIMIT", "box_mass", "box_mass_into", "box_mass_terms",
    "iso_masses", "mass_jacobian", "walls",
]

# SciPy's double ndtr(double, int skip_dispatch), bound by symbol name (so that the compiled
# kernels can be cached: the address is resolved when they are loaded)
_llvm.add_symbol(
    "ergodic_dso_ndtr",
    get_cython_function_address("scipy.special.cython_special", "__pyx_fuse_1ndtr"),
)
_ndtr = types.ExternalFunction("ergodic_dso_ndtr", types.float64(types.float64, types.intc))

_GX, _GW = corner_rules()
_GN = np.array([6, 12, 20], np.int64)
MAX_NODES = 20  # the largest rule of _GN
_HX, _HW = tail_rule()
_INV_2PI = 1.0 / (2.0 * math.pi)
_C = 1.0 / math.sqrt(2.0 * math.pi)
_LN2 = math.log(2.0)
# axis_mass's one-CDF intervals: an end beyond _FAR has Phi(_FAR) = 1.05e-21, below half
# the spacing of floats under any Phi >= Phi(_NEAR) = 1.35e-3 (>= 2^-10: spacing >= 2^-63),
# so the difference rounds to the other end's CDF exactly
_FAR = -9.5
_NEAR = -3.0


@njit(cache=True, error_model="numpy", inline="always")
def _ndtr_diff(a: float, b: float) -> float:
    """``Phi(b) - Phi(a)`` on the side of the origin that avoids cancellation."""
    if a > 0.0:
        return _ndtr(-a, 0) - _ndtr(-b, 0)
    return _ndtr(b, 0) - _ndtr(a, 0)


@njit(cache=True, error_model="numpy", inline="always")
def axis_mass(a: float, b: float, zf: float) -> float:
    """``Phi(b) - Phi(a)``; 1 for ``a <= -zf`` and ``b >= zf`` (``zf >= 9``: what it rounds
    to). With one end beyond 9.5 deviations and the other within 3 of the far side, one CDF:
    the difference :func:`_ndtr_diff` would round to, to the bit (the left-out CDF is below
    half an ulp of the kept one)."""
    if a <= -zf and b >= zf:
        return 1.0
    if a <= _FAR:
        if b >= _NEAR:
            return _ndtr(b, 0)
    elif b >= -_FAR and a <= -_NEAR:
        return _ndtr(-a, 0) if a > 0.0 else 1.0 - _ndtr(a, 0)
    return _ndtr_diff(a, b)


@njit(cache=True, error_model="numpy")
def iso_masses(means, std, cells, zf):
    """The twin of :func:`~ergodic_dso.measures._boxes.box_mass_iso` on points: the mass of
    ``N(means[p], std[p]^2 I)`` in the cells, ``sum_r prod_k [Phi((hi_rk - m_k) / s) -
    Phi((lo_rk - m_k) / s)]``, ``means (M, d)``, ``std (M,)``, ``cells (R, 2, d)``, all
    float64; returns ``(M,)``. A cell beyond ``zf`` standard units on an axis is left out
    (its mass is below ``Phi(-zf)``), an axis interval from below ``-zf`` to beyond ``zf``
    counts 1 (the module docstring's rules)."""
    M, d = means.shape
    R = cells.shape[0]
    out = np.zeros(M)
    for p in range(M):
        s = std[p]
        tot = 0.0
        for r in range(R):
            prod = 1.0
            for k in range(d):
                a = (cells[r, 0, k] - means[p, k]) / s
                b = (cells[r, 1, k] - means[p, k]) / s
                if a >= zf or b <= -zf:
                    prod = 0.0
                    break
                prod *= axis_mass(a, b, zf)
            tot += prod
        out[p] = tot
    return out


@njit(cache=True, error_model="numpy", inline="always")
def far_cell(A0: float, B0: float, A1: float, B1: float, zf: float) -> bool:
    """Whether a cell ``[A0, B0] x [A1, B1]`` in standard units lies beyond ``zf`` on an
    axis (its mass at most ``Phi(-zf)``)."""
    return A0 >= zf or B0 <= -zf or A1 >= zf or B1 <= -zf


@njit(cache=True, error_model="numpy", inline="always")
def axis_units(lo: float, hi: float, m: float, s: float) -> tuple[float, float]:
    """An axis interval ``[lo, hi]`` in the standard units of mean ``m`` and deviation ``s``
    (numbers, not the cells' array: an inlined call that takes an array counts a
    reference)."""
    return (lo - m) / s, (hi - m) / s


@njit(cache=True, error_model="numpy")
def _tail_integral(h, k, a):
    """``I(h, k) = (1 / 2 pi) int_0^a exp(-b^2 / (2 t^2) - h k / (1 + r)) / r dt``, ``r =
    sqrt(1 - t^2)``, ``b = h - k``, on the panels of the module docstring."""
    b = abs(h - k)
    hk = h * k
    b2 = 0.5 * b * b
    tmin = b / 9.0
    tot = 0.0
    top = a
    j = 0
    while b > 0.0 and top > tmin and j < MAX_PANELS:
        hi = math.log(top)
        c = hi - 0.5 * _LN2
        for i in range(12):
            t = math.exp(c + 0.5 * _LN2 * _HX[i])
            r = math.sqrt(1.0 - t * t)
            tot += 0.5 * _LN2 * _HW[i] * t * math.exp(-b2 / (t * t) - hk / (1.0 + r)) / r
        top *= 0.5
        j += 1
    for i in range(12):
        t = 0.5 * top * (1.0 + _HX[i])
        r = math.sqrt(1.0 - t * t)
        tot += 0.5 * top * _HW[i] * math.exp(-b2 / (t * t) - hk / (1.0 + r)) / r
    return tot * _INV_2PI


@njit(cache=True, error_model="numpy", inline="always")
def _line_mass(lo0, hi0, lo1, hi1):
    """``P(Z in [lo0, hi0] and Z in [lo1, hi1])`` for one standard normal ``Z``."""
    lo, hi = max(lo0, lo1), min(hi0, hi1)
    return _ndtr_diff(lo, hi) if lo < hi else 0.0


@njit(cache=True, error_model="numpy", inline="always")
def _phi2(h, k, rho, ir2, ir):
    """The standard bivariate normal density at ``(h, k)``, correlation ``rho``, ``ir2 = 1 /
    (1 - rho^2)``, ``ir = 1 / sqrt(1 - rho^2)``."""
    return _INV_2PI * ir * math.exp(-0.5 * (h * h - 2.0 * rho * h * k + k * k) * ir2)


@njit(cache=True, error_model="numpy", inline="always")
def _density(ee):
    """The standard normal density ``phi(e)`` from ``ee = e^2``."""
    return _C * math.exp(-0.5 * ee)


@njit(cache=True, error_model="numpy", inline="always")
def _edge(d, e, lo, hi, rho, ir, zf):
    """The mass's partial along an edge at ``e`` in standard units: its density ``d =
    phi(e)`` times the conditional mass of the other axis's ``[lo, hi]`` there."""
    return d * axis_mass((lo - rho * e) * ir, (hi - rho * e) * ir, zf)


@njit(cache=True, error_model="numpy")
def box_mass(mb0, mb1, e0, e1, e2, cells, threshold, jac, neglect=NEGLIGIBLE):
    """The mass of ``N((mb0, mb1), L L^T)``, ``L = [[e0, 0], [e1, e2]]``, in the union of
    ``cells (R, 2, 2)`` and its partials ``d / d (m0, m1, l0, l1, l2)`` written into ``jac
    (5,)``, by the corner CDFs of the module docstring. The per-cell masses are clipped at
    zero (round-off can leave ``-1e-17`` where the true mass is below it); terms bounded
    by ``exp(-neglect)`` are left out (the module docstring; ``inf``: none)."""
    return box_mass_into(mb0, mb1, e0, e1, e2, cells, threshold, jac, neglect,
                         np.empty((2, MAX_NODES)))


@njit(cache=True, error_model="numpy")
def box_mass_into(mb0, mb1, e0, e1, e2, cells, threshold, jac, neglect, nodes):
    """:func:`box_mass` with the quadrature's nodes ``sin(theta_i)`` and ``1 / cos^2(theta_i)``
    written into ``nodes (2, >= MAX_NODES)``, a work array the caller keeps."""
    tot, j0, j1, j2, j3, j4 = box_mass_terms(mb0, mb1, e0, e1, e2, cells, threshold, neglect,
                                             nodes)
    jac[0], jac[1], jac[2], jac[3], jac[4] = j0, j1, j2, j3, j4
    return tot


@njit(cache=True, error_model="numpy", inline="always")
def box_mass_terms(mb0, mb1, e0, e1, e2, cells, threshold, neglect, nodes):
    """:func:`box_mass_into` returning ``(mass, d/dm0, d/dm1, d/dl0, d/dl1, d/dl2)``, for the
    fused evaluation (:mod:`~ergodic_dso.problem._fused2_numba`), which calls it a hundred
    times per evaluation: inlined there, with the partials returned as numbers and the nodes
    in a work array it keeps, a call allocates nothing and counts references to two arrays
    only (numba counts them atomically; two small allocations per call were about a tenth
    of the walls' time, the reference counts of its helpers' array arguments another
    tenth)."""
    s1 = math.sqrt(e1 * e1 + e2 * e2)
    rho = max(-RHO_MAX, min(RHO_MAX, e1 / s1))
    high = not abs(rho) < RHO_LIMIT
    # uncorrelated (an axis-aligned spread, l1 = 0): the mass is P0 P1 and the conditional
    # masses along the edges are the axis masses, so the corner sums (whose weight asin(rho)
    # / (4 pi) is 0) are left out and the axis masses reused; the same numbers to the bit
    flat = rho == 0.0
    k = 0 if abs(rho) < 0.3 else (1 if abs(rho) < 0.75 else 2)
    n = _GN[k]
    asr = math.asin(rho)
    ready = False  # the nodes, computed for the first corner that needs them
    scale = asr / (4.0 * math.pi)
    r2 = (1.0 - rho) * (1.0 + rho)
    a = math.sqrt(r2)
    ir2 = 1.0 / r2
    ir = 1.0 / a
    qe = 2.0 * neglect  # an edge beyond this A^2 is left out
    qc = qe * (1.0 + abs(rho))  # a corner beyond this h^2 + k^2
    zf = math.sqrt(qe)  # a cell beyond this on an axis
    tot = g_m0 = g_m1 = g_l0 = g_s1 = g_rho = 0.0
    # cells one above the other share their first axis's interval (a wall cut into cells
    # around a door): its mass and its edges' densities are kept from the last cell that
    # computed them (the same numbers: the same interval, point and deviation)
    mx_lo = mx_hi = dx_lo = dx_hi = math.nan
    p0_kept = dA0 = dB0 = 0.0
    for r in range(cells.shape[0]):
        # standard units, and the test of active_cells: both marginal masses above the
        # threshold
        lo0, hi0 = cells[r, 0, 0], cells[r, 1, 0]
        A0, B0 = axis_units(lo0, hi0, mb0, e0)
        A1, B1 = axis_units(cells[r, 0, 1], cells[r, 1, 1], mb1, s1)
        if far_cell(A0, B0, A1, B1, zf):
            continue
        if lo0 == mx_lo and hi0 == mx_hi:
            p0 = p0_kept
        else:
            p0 = axis_mass(A0, B0, zf)
            mx_lo, mx_hi, p0_kept = lo0, hi0, p0
        p1 = axis_mass(A1, B1, zf)
        if not min(p0, p1) > threshold:
            continue
        a0, b0, a1, b1 = A0 * A0, B0 * B0, A1 * A1, B1 * B1
        if high:
            if rho > 0.0:
                mass = _line_mass(A0, B0, A1, B1) - (
                    _tail_integral(B0, B1, a) - _tail_integral(A0, B1, a)
                    - _tail_integral(B0, A1, a) + _tail_integral(A0, A1, a)
                )
            else:
                mass = _line_mass(A0, B0, -B1, -A1) + (
                    _tail_integral(B0, -B1, a) - _tail_integral(A0, -B1, a)
                    - _tail_integral(B0, -A1, a) + _tail_integral(A0, -A1, a)
                )
            g_rho += (
                _phi2(B0, B1, rho, ir2, ir)
                - _phi2(A0, B1, rho, ir2, ir)
                - _phi2(B0, A1, rho, ir2, ir)
                + _phi2(A0, A1, rho, ir2, ir)
            )
        else:
            # the corners, each with its share of the mass and of dG / drho
            # (summed in the order of the full expression, so that nothing left out gives
            # the same rounding)
            corners = dens = 0.0
            if not (flat or ready) and min(b0 + b1, a0 + b1, b0 + a1, a0 + a1) < qc:
                for i in range(n):
                    si = math.sin(0.5 * asr * (1.0 + _GX[k, i]))
                    nodes[0, i] = si
                    nodes[1, i] = 1.0 / (1.0 - si * si)
                ready = True
            # the corners (B0, B1) +, (A0, B1) -, (B0, A1) -, (A0, A1) +, each sum that of
            # sum_i w_i exp((h k s_i - (h^2 + k^2) / 2) c_i) over the first n nodes
            for ci in range(4):
                h = B0 if ci == 0 or ci == 2 else A0
                kk = B1 if ci < 2 else A1
                if (b0 if ci == 0 or ci == 2 else a0) + (b1 if ci < 2 else a1) < qc:
                    plus = ci == 0 or ci == 3
                    if not flat:
                        hk = h * kk
                        hs = 0.5 * (h * h + kk * kk)
                        cs = 0.0
                        for i in range(n):
                            cs += _GW[k, i] * math.exp((hk * nodes[0, i] - hs) * nodes[1, i])
                        corners = corners + cs if plus else corners - cs
                    d = _phi2(h, kk, rho, ir2, ir)
                    dens = dens + d if plus else dens - d
            mass = p0 * p1 if flat else p0 * p1 + scale * corners
            g_rho += dens
        tot += max(mass, 0.0)
        # each edge: its density times the conditional mass of the other axis along it
        # (uncorrelated: that axis's own mass, (lo - 0 e) / 1 = lo); the first axis's
        # densities kept per interval
        if not (lo0 == dx_lo and hi0 == dx_hi):
            dA0 = _density(a0) if a0 < qe else 0.0
            dB0 = _density(b0) if b0 < qe else 0.0
            dx_lo, dx_hi = lo0, hi0
        dA1 = _density(a1) if a1 < qe else 0.0
        dB1 = _density(b1) if b1 < qe else 0.0
        if flat:
            gA0 = -(dA0 * p1) if a0 < qe else 0.0
            gB0 = dB0 * p1 if b0 < qe else 0.0
            gA1 = -(dA1 * p0) if a1 < qe else 0.0
            gB1 = dB1 * p0 if b1 < qe else 0.0
        else:
            gA0 = -_edge(dA0, A0, A1, B1, rho, ir, zf) if a0 < qe else 0.0
            gB0 = _edge(dB0, B0, A1, B1, rho, ir, zf) if b0 < qe else 0.0
            gA1 = -_edge(dA1, A1, A0, B0, rho, ir, zf) if a1 < qe else 0.0
            gB1 = _edge(dB1, B1, A0, B0, rho, ir, zf) if b1 < qe else 0.0
        # A0 = (lo0 - m0) / s0: d A0 / d m0 = -1 / s0, d A0 / d s0 = -A0 / s0 (axis 1 alike)
        g_m0 -= (gA0 + gB0) / e0
        g_l0 -= (gA0 * A0 + gB0 * B0) / e0
        g_m1 -= (gA1 + gB1) / s1
        g_s1 -= (gA1 * A1 + gB1 * B1) / s1
    # s1 = sqrt(l1^2 + l2^2), rho = l1 / s1: d rho / d l1 = l2^2 / s1^3, d rho / d l2 =
    # -l1 l2 / s1^3
    is3 = 1.0 / (s1 * s1 * s1)
    return (tot, g_m0, g_m1, g_l0, g_s1 * e1 / s1 + g_rho * e2 * e2 * is3,
            g_s1 * e2 / s1 - g_rho * e1 * e2 * is3)


@njit(cache=True, error_model="numpy")
def mass_jacobian(m0, m1, l0, l1, l2, cells, threshold, mass, jac, neglect=NEGLIGIBLE):
    """:func:`box_mass` of every point ``b``: ``m0, m1, l0, l1, l2 (B,)`` float64, into
    ``mass (B,)`` and ``jac (B, 5)``."""
    for b in range(m0.shape[0]):
        mass[b] = box_mass(m0[b], m1[b], l0[b], l1[b], l2[b], cells, threshold, jac[b],
                           neglect)


def walls(m0, m1, l0, l1, l2, cells, threshold: float, neglect: float = NEGLIGIBLE):
    """:func:`mass_jacobian` on NumPy arrays of any float dtype (computed in float64):
    returns ``mass (B,)`` and ``jac (B, 5)`` in the input dtype; ``neglect``: the terms left
    out (the module docstring; ``inf``: none)."""
    dtype = m0.dtype
    f = [np.ascontiguousarray(a, dtype=np.float64) for a in (m0, m1, l0, l1, l2)]
    B = f[0].shape[0]
    mass = np.empty(B)
    jac = np.empty((B, 5))
    mass_jacobian(
        *f,
        np.ascontiguousarray(cells, dtype=np.float64),
        float(threshold),
        mass,
        jac,
        float(neglect),
    )
    if dtype != np.float64:
        return mass.astype(dtype), jac.astype(dtype)
    return mass, jac
