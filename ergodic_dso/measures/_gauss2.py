"""The 2-D box mass of a correlated Gaussian, written out: Genz's conditioning on the entries
of the Cholesky factor ``L = [[l0, 0], [l1, l2]]``, with its gradient by hand.

* :func:`chol2`: the factor of 2x2 SPD matrices, elementwise.
* :func:`genz2_forward`, :func:`genz2_backward`: the cubature per (point, cell) pair and its
  vector-Jacobian product, in an array namespace of :mod:`~ergodic_dso.measures._ops`.
* :class:`Genz2`: the two as one autograd node; :func:`box_mass_chol2`: the mass of
  ``N(m, L L^T)`` in a union of disjoint boxes.
"""

from __future__ import annotations

import math
from types import ModuleType

import torch
from torch import Tensor

from ergodic_dso._compat import optional_module
from ergodic_dso.measures._boxes import active_cells, legendre, ndtr_diff_ops
from ergodic_dso.measures._ops import TorchOps

__all__ = [
    "Genz2",
    "box_mass_chol2",
    "chol2",
    "fused_walls",
    "genz2_backward",
    "genz2_forward",
]


def fused_walls() -> ModuleType | None:
    """The numba twin of the cubature and its Jacobian
    (:mod:`~ergodic_dso.measures._genz2_numba`), compiled or loaded from numba's cache on
    first use; ``None`` where numba is not installed."""
    return optional_module("ergodic_dso.measures._genz2_numba")


def chol2(c00: Tensor, c01: Tensor, c11: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Cholesky factor of 2x2 SPD matrices, elementwise: ``l0 = sqrt(c00)``, ``l1 = c01 /
    l0``, ``l2 = sqrt(c11 - l1^2)`` (``L = [[l0, 0], [l1, l2]]``), all ``(...)``."""
    l0 = torch.sqrt(c00)
    l1 = c01 / l0
    return l0, l1, torch.sqrt(c11 - l1 * l1)


def genz2_forward(ops, m0, m1, l0, l1, l2, c, u, w):
    """The 2-D Genz cubature per (point, cell) pair and what its gradient needs.

    ``m0, m1, l0, l1, l2 (E,)``, the pairs' cells ``c (E, 2, 2)``, nodes ``u`` and weights
    ``w (Q,)``; returns the masses ``(E,)`` and the saved intermediates (see
    :func:`genz2_backward`).
    """
    eps = ops.eps(m0)
    a0 = (c[:, 0, 0] - m0) / l0
    b0 = (c[:, 1, 0] - m0) / l0
    P0 = ndtr_diff_ops(ops, a0, b0)
    p = ops.ndtr(a0)[:, None] + u * P0[:, None]
    inside = (p > eps) & (p < 1 - eps)
    z = ops.ndtri(ops.clip(p, eps, 1 - eps))  # (E, Q)
    shift = l1[:, None] * z
    il2 = (1.0 / l2)[:, None]
    al = ((c[:, 0, 1] - m1)[:, None] - shift) * il2
    be = ((c[:, 1, 1] - m1)[:, None] - shift) * il2
    Q = ndtr_diff_ops(ops, al, be) @ w
    return P0 * Q, (a0, b0, P0, Q, z, al, be, inside, l0, l1, l2, u, w)


def genz2_backward(ops, saved, grad):
    """Vector-Jacobian product of :func:`genz2_forward`: ``grad (E,)`` to the gradients in
    ``(m0, m1, l0, l1, l2)`` (see :class:`Genz2` for the formulas)."""
    a0, b0, P0, Q, z, al, be, inside, l0, l1, l2, u, w = saved
    c = 1.0 / math.sqrt(2.0 * math.pi)
    phi_al = c * ops.exp(-0.5 * al * al)
    phi_be = c * ops.exp(-0.5 * be * be)
    delta = phi_be - phi_al  # (E, Q)
    eps_ = be * phi_be - al * phi_al
    gP0 = grad * P0
    il2 = 1.0 / l2
    g_m1 = -gP0 * (delta @ w) * il2
    g_l1 = -gP0 * ((z * delta) @ w) * il2
    g_l2 = -gP0 * (eps_ @ w) * il2
    # dz / dp = 1 / phi(z) where the clamp of the CDF value is not active
    r = ops.where(inside, w * delta * ops.exp(0.5 * z * z) / c, 0.0)
    Ka = r @ (1.0 - u)
    Kb = r @ u
    k = gP0 * l1 * il2
    phi_a0 = c * ops.exp(-0.5 * a0 * a0)
    phi_b0 = c * ops.exp(-0.5 * b0 * b0)
    g_a0 = -phi_a0 * (grad * Q + k * Ka)
    g_b0 = phi_b0 * (grad * Q - k * Kb)
    il0 = 1.0 / l0
    g_m0 = -(g_a0 + g_b0) * il0
    g_l0 = -(g_a0 * a0 + g_b0 * b0) * il0
    return g_m0, g_m1, g_l0, g_l1, g_l2


class Genz2(torch.autograd.Function):
    """The 2-D Genz cubature of :func:`box_mass_chol2` on its active (point, cell) pairs,
    with the gradient written out (first derivatives only).

    Per pair, with ``P0 = Phi(b0) - Phi(a0)``, ``z_q = Phi^{-1}((1 - u_q) Phi(a0) + u_q
    Phi(b0))``, ``alpha_q, beta_q = (lo1 | hi1 - m1 - l1 z_q) / l2``, ``P1_q = Phi(beta_q) -
    Phi(alpha_q)`` and the value ``P0 Q``, ``Q = sum_q w_q P1_q``:

    * ``d / d m1 = -P0 sum_q w_q delta_q / l2``, ``d / d l1 = -P0 sum_q w_q z_q delta_q / l2``,
      ``d / d l2 = -P0 sum_q w_q eps_q / l2`` with ``delta_q = phi(beta_q) - phi(alpha_q)``,
      ``eps_q = beta_q phi(beta_q) - alpha_q phi(alpha_q)``;
    * through ``a0`` and ``b0`` (``d z_q / d a0 = (1 - u_q) phi(a0) / phi(z_q)``, ``d z_q / d b0
      = u_q phi(b0) / phi(z_q)``, zero where the clamp of the CDF value is active):
      ``d / d a0 = -phi(a0) (Q + P0 (l1 / l2) K_a)``, ``d / d b0 = phi(b0) (Q - P0 (l1 / l2)
      K_b)`` with ``K_a, K_b = sum_q w_q delta_q (1 - u_q | u_q) / phi(z_q)``; then ``d a0 / d
      m0 = -1 / l0``, ``d a0 / d l0 = -a0 / l0`` and likewise for ``b0``.
    """

    @staticmethod
    def forward(ctx, m0, m1, l0, l1, l2, c, u, w):
        value, ctx.saved = genz2_forward(TorchOps, m0, m1, l0, l1, l2, c, u, w)
        return value

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        return (*genz2_backward(TorchOps, ctx.saved, grad), None, None, None)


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
    ``L = [[l0, 0], [l1, l2]]``: Genz's conditioning (see
    :func:`~ergodic_dso.measures._genz.box_mass_full`) written out.

    .. math:: P = \\sum_r (\\Phi(b_0) - \\Phi(a_0)) \\sum_q w_q
              [\\Phi(b_1(z_q)) - \\Phi(a_1(z_q))]

    with ``a_0 = (lo_0 - m_0) / l_0``, ``b_0 = (hi_0 - m_0) / l_0``, ``z_q =
    Phi^{-1}(Phi(a_0) + u_q (Phi(b_0) - Phi(a_0)))``, ``a_1 = (lo_1 - m_1 - l_1 z_q) / l_2``
    and ``b_1`` likewise, Gauss-Legendre nodes ``u_q`` and weights ``w_q`` (``nodes`` of
    them). Exact for ``l_1 = 0`` (diagonal covariances). Only the (point, cell) pairs that can
    carry mass are computed (:func:`~ergodic_dso.measures._boxes.active_cells`); the others add
    less than round-off. The cubature is one autograd node (:class:`Genz2`, first derivatives only).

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
    u, w = legendre(nodes, dtype, device)
    mass = Genz2.apply(m0[b], m1[b], l0[b], l1[b], l2[b], cells[r], u, w)
    return out.index_add(0, b, mass)
