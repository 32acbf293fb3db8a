"""The 2-D box mass of a correlated Gaussian, written out on the entries of the Cholesky
factor ``L = [[l0, 0], [l1, l2]]``, with its gradient by hand.

* :func:`chol2`: the factor of 2x2 SPD matrices, elementwise.
* :func:`bvn2_forward`, :func:`bvn2_backward`: the mass per (point, cell) pair from the
  bivariate normal CDF at the cell's corners and its vector-Jacobian product, in an array
  namespace of :mod:`~ergodic_dso.measures._ops`;
* :class:`Bvn2`: the two as one autograd node; :func:`box_mass_chol2`: the mass of ``N(m, L
  L^T)`` in a union of disjoint boxes.

:mod:`~ergodic_dso.measures._bvn2_numba` (its compiled twin) derives the formulas: Drezner
and Wesolowsky's integral over the correlation with the Gauss-Legendre rules of Genz (2004)
for ``|rho| < 0.925``, the same integral from ``|rho| = 1`` on panels in ``log t`` above.
Both are within ``4e-16`` of adaptive quadrature on the boxes of
``tests/measures/test_bvn2.py``; Genz's 24-node conditioning, which this replaced in 2-D, is
exact for ``rho = 0`` only and was off by up to ``5e-4`` (absolute) at high correlations.
"""

from __future__ import annotations

import math
from types import ModuleType

import torch
from torch import Tensor

from ergodic_dso._compat import optional_module
from ergodic_dso.measures._boxes import (
    MAX_PANELS,
    RHO_LIMIT,
    RHO_MAX,
    active_cells,
    corner_rule_index,
    corner_rules,
    ndtr_diff_ops,
    tail_rule,
)
from ergodic_dso.measures._ops import TorchOps

__all__ = [
    "MAX_PANELS",
    "RHO_LIMIT",
    "Bvn2",
    "box_mass_chol2",
    "bvn2_backward",
    "bvn2_forward",
    "chol2",
    "fused_walls",
]

_RULE_X, _RULE_W = corner_rules()
_HX, _HW = tail_rule()
_C = 1.0 / math.sqrt(2.0 * math.pi)
_LN2 = math.log(2.0)


def fused_walls() -> ModuleType | None:
    """The numba kernels of the 2-D box mass and its Jacobian
    (:mod:`~ergodic_dso.measures._bvn2_numba`: the twin of :func:`bvn2_forward`), compiled
    or loaded from numba's cache on first use; ``None`` where numba is not installed."""
    return optional_module("ergodic_dso.measures._bvn2_numba")


def chol2(c00: Tensor, c01: Tensor, c11: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Cholesky factor of 2x2 SPD matrices, elementwise: ``l0 = sqrt(c00)``, ``l1 = c01 /
    l0``, ``l2 = sqrt(c11 - l1^2)`` (``L = [[l0, 0], [l1, l2]]``), all ``(...)``."""
    l0 = torch.sqrt(c00)
    l1 = c01 / l0
    return l0, l1, torch.sqrt(c11 - l1 * l1)


def _like(a, like):
    """The NumPy constant ``a`` as an array of ``like``'s kind, dtype and device."""
    if isinstance(like, Tensor):
        return torch.as_tensor(a, dtype=like.dtype, device=like.device)
    return a.astype(like.dtype, copy=False)


def _low_corners(ops, A0, B0, A1, B1, rho):
    """``asin(rho) / (4 pi) sum_corners +- sum_i w_i exp((h k s_i - (h^2 + k^2) / 2) /
    (1 - s_i^2))`` per pair (``|rho| < RHO_LIMIT``)."""
    gx, gw = _like(_RULE_X, rho), _like(_RULE_W, rho)
    k = corner_rule_index(rho)
    x, w = gx[k], gw[k]  # (E, 20), zero weights past the rule's nodes
    asr = ops.asin(rho)
    sn = ops.sin((0.5 * asr)[:, None] * (1.0 + x))
    cc = 1.0 / (1.0 - sn * sn)

    def corner(h, q):
        hk = (h * q)[:, None]
        hs = (0.5 * (h * h + q * q))[:, None]
        return (w * ops.exp((hk * sn - hs) * cc)).sum(-1)

    corners = corner(B0, B1) - corner(A0, B1) - corner(B0, A1) + corner(A0, A1)
    return asr / (4 * math.pi) * corners


def _tail_integral(ops, h, q, a):
    """``I(h, q) = (1 / 2 pi) int_0^a exp(-b^2 / (2 t^2) - h q / (1 + r)) / r dt`` per
    entry (``r = sqrt(1 - t^2)``, ``b = h - q``): the panels ``[a 2^-(j+1), a 2^-j]`` while
    ``a 2^-j > |b| / 9`` (at most ``MAX_PANELS``), 12 Gauss-Legendre nodes in ``log t``
    each, and the rest ``[0, a 2^-J]`` by 12 nodes in ``t``
    (:mod:`~ergodic_dso.measures._bvn2_numba` says why)."""
    b = abs(h - q)
    hq = h * q
    b2 = (0.5 * b * b)[:, None]
    tmin = b / 9.0
    x, w = _like(_HX, h), _like(_HW, h)
    tot = ops.zeros(h.shape, h)
    top = a + 0.0 * h
    for _ in range(MAX_PANELS):
        on = (b > 0) & (top > tmin)
        if not bool(on.any()):
            break
        t = ops.exp((ops.log(top) - 0.5 * _LN2)[:, None] + (0.5 * _LN2) * x)
        r = ops.sqrt(1.0 - t * t)
        f = (0.5 * _LN2) * (w * t * ops.exp(-b2 / (t * t) - hq[:, None] / (1.0 + r)) / r).sum(-1)
        tot = tot + ops.where(on, f, 0.0 * f)
        top = ops.where(on, 0.5 * top, top)
    t = (0.5 * top)[:, None] * (1.0 + x)
    r = ops.sqrt(1.0 - t * t)
    f = (0.5 * top) * (w * ops.exp(-b2 / (t * t) - hq[:, None] / (1.0 + r)) / r).sum(-1)
    return (tot + f) / (2 * math.pi)


def _high_mass(ops, A0, B0, A1, B1, rho):
    """The box mass per pair for ``|rho| >= RHO_LIMIT``: the box's mass on the diagonal
    (anti-diagonal for ``rho < 0``) of the fully correlated normal, corrected by the four
    corners' :func:`_tail_integral`."""
    a = ops.sqrt((1.0 - rho) * (1.0 + rho))
    sg = ops.where(rho > 0, 1.0 + 0.0 * rho, -1.0 + 0.0 * rho)  # Y = sg Z at |rho| = 1
    # [A1, B1] for rho > 0, [-B1, -A1] for rho < 0
    lo1 = ops.where(rho > 0, A1, -B1)
    hi1 = ops.where(rho > 0, B1, -A1)
    lo = ops.where(A0 > lo1, A0, lo1)
    hi = ops.where(B0 < hi1, B0, hi1)
    diag = ops.where(lo < hi, ndtr_diff_ops(ops, ops.where(lo < hi, lo, hi - 1.0), hi), 0.0 * lo)
    corners = (
        _tail_integral(ops, B0, sg * B1, a) - _tail_integral(ops, A0, sg * B1, a)
        - _tail_integral(ops, B0, sg * A1, a) + _tail_integral(ops, A0, sg * A1, a)
    )
    return diag - sg * corners


def bvn2_forward(ops, m0, m1, l0, l1, l2, c):
    """The mass of ``N(m, L L^T)`` per (point, cell) pair from the bivariate normal CDF at
    the cell's corners, and what :func:`bvn2_backward` needs.

    With ``s1 = sqrt(l1^2 + l2^2)``, ``rho = l1 / s1`` and the cell in standard units,
    ``[A0, B0] x [A1, B1]`` (``A0 = (lo0 - m0) / l0``, ``A1 = (lo1 - m1) / s1``, ...), for
    ``|rho| < RHO_LIMIT``

    .. math:: G = P_0 P_1 + \\frac{\\arcsin \\rho}{4 \\pi} \\sum_{corners} \\pm
              \\sum_i w_i \\exp\\frac{h k s_i - (h^2 + k^2) / 2}{1 - s_i^2}

    ``P_0, P_1`` the axes' CDF differences, ``s_i = sin(asin(rho) (1 + x_i) / 2)`` on the
    Gauss-Legendre rule of :func:`~ergodic_dso.measures._boxes.corner_rules` for ``|rho|``
    (6, 12 or 20 nodes); above it the integral over the correlation from ``|rho| = 1``
    (:func:`_high_mass`). Clipped at zero. ``m0 .. l2 (E,)``, ``c (E, 2, 2)``; returns the
    masses ``(E,)`` and the saved intermediates.
    """
    s1 = ops.sqrt(l1 * l1 + l2 * l2)
    rho = ops.clip(l1 / s1, -RHO_MAX, RHO_MAX)
    A0 = (c[:, 0, 0] - m0) / l0
    B0 = (c[:, 1, 0] - m0) / l0
    A1 = (c[:, 0, 1] - m1) / s1
    B1 = (c[:, 1, 1] - m1) / s1
    base = ndtr_diff_ops(ops, A0, B0) * ndtr_diff_ops(ops, A1, B1)
    below = abs(rho) < RHO_LIMIT
    high = ops.flatnonzero(~below)
    if high.shape[0] == 0:
        mass = base + _low_corners(ops, A0, B0, A1, B1, rho)
    else:
        low = ops.flatnonzero(below)
        mass = ops.zeros(m0.shape, m0)
        mass[low] = base[low] + _low_corners(ops, A0[low], B0[low], A1[low], B1[low], rho[low])
        mass[high] = _high_mass(ops, A0[high], B0[high], A1[high], B1[high], rho[high])
    mass = ops.where(mass > 0, mass, 0.0 * mass)
    return mass, (A0, B0, A1, B1, rho, s1, l0, l1, l2)


def bvn2_backward(ops, saved, grad):
    """Vector-Jacobian product of :func:`bvn2_forward`: ``grad (E,)`` to the gradients in
    ``(m0, m1, l0, l1, l2)``, from the partials of the exact mass: ``dG / dB0 = phi(B0)
    [Phi((B1 - rho B0) / r) - Phi((A1 - rho B0) / r)]`` (``r = sqrt(1 - rho^2)``; ``-phi(A0)
    [...]`` at ``A0``, the axes swapped for ``A1, B1``), ``dG / drho = sum_corners +-
    phi2(h, k; rho)``, chained through ``s0 = l0``, ``s1`` and ``rho``."""
    A0, B0, A1, B1, rho, s1, l0, l1, l2 = saved
    ir2 = 1.0 / ((1.0 - rho) * (1.0 + rho))
    ir = ops.sqrt(ir2)

    def edge(h, lo, hi):
        # phi(h) times the conditional mass of the other axis along the edge at h
        return _C * ops.exp(-0.5 * h * h) * ndtr_diff_ops(ops, (lo - rho * h) * ir,
                                                          (hi - rho * h) * ir)

    def phi2(h, q):
        return (0.5 / math.pi) * ir * ops.exp(-0.5 * (h * h - 2.0 * rho * h * q + q * q) * ir2)

    gA0, gB0 = -edge(A0, A1, B1), edge(B0, A1, B1)
    gA1, gB1 = -edge(A1, A0, B0), edge(B1, A0, B0)
    g_rho = phi2(B0, B1) - phi2(A0, B1) - phi2(B0, A1) + phi2(A0, A1)
    g_m0 = -(gA0 + gB0) / l0
    g_l0 = -(gA0 * A0 + gB0 * B0) / l0
    g_m1 = -(gA1 + gB1) / s1
    g_s1 = -(gA1 * A1 + gB1 * B1) / s1
    is3 = 1.0 / (s1 * s1 * s1)
    g_l1 = g_s1 * l1 / s1 + g_rho * l2 * l2 * is3
    g_l2 = g_s1 * l2 / s1 - g_rho * l1 * l2 * is3
    return tuple(grad * g for g in (g_m0, g_m1, g_l0, g_l1, g_l2))


class Bvn2(torch.autograd.Function):
    """:func:`bvn2_forward` and :func:`bvn2_backward` as one autograd node (first
    derivatives only): the 2-D box mass of :func:`box_mass_chol2` on its active (point,
    cell) pairs."""

    @staticmethod
    def forward(ctx, m0, m1, l0, l1, l2, c):
        value, ctx.saved = bvn2_forward(TorchOps, m0, m1, l0, l1, l2, c)
        return value

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        return (*bvn2_backward(TorchOps, ctx.saved, grad), None)


def box_mass_chol2(
    m0: Tensor,
    m1: Tensor,
    l0: Tensor,
    l1: Tensor,
    l2: Tensor,
    cells: Tensor,
    nodes: int = 24,
) -> Tensor:
    """Mass of ``N(m, L L^T)`` in a union of disjoint boxes in 2-D, from the entries of
    ``L = [[l0, 0], [l1, l2]]``:

    .. math:: P = \\sum_r P(lo_r \\le X \\le hi_r)

    per (point, cell) pair from the bivariate normal CDF at the cell's corners
    (:func:`bvn2_forward`, accurate to about double precision for every correlation; exactly
    the product of the axes' CDF differences for ``l_1 = 0``). Only the (point, cell) pairs
    that can carry mass are computed (:func:`~ergodic_dso.measures._boxes.active_cells`);
    the others add less than round-off. One autograd node (:class:`Bvn2`, first derivatives
    only). ``nodes`` is not used in 2-D (the cubature of
    :func:`~ergodic_dso.measures._genz.box_mass_full` beyond).

    ``m0, m1, l0, l1, l2`` all ``(B,)``, ``cells (R, 2, 2)``; returns ``(B,)``.
    """
    B, R = m0.shape[0], cells.shape[0]
    dtype, device = m0.dtype, m0.device
    out = torch.zeros(B, dtype=dtype, device=device)
    with torch.no_grad():
        std = torch.stack([l0, torch.sqrt(l1 * l1 + l2 * l2)], -1)
        idx = active_cells(torch.stack([m0, m1], -1), std, cells)
    if idx.numel() == 0:
        return out
    b, r = idx // R, idx % R
    mass = Bvn2.apply(m0[b], m1[b], l0[b], l1[b], l2[b], cells[r])
    return out.index_add(0, b, mass)
