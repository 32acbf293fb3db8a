"""The box mass of a correlated Gaussian in any dimension by Genz's sequential conditioning,
:func:`box_mass_full`; in 2-D it is the written-out
:func:`~ergodic_dso.measures._gauss2.box_mass_chol2`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ergodic_dso.measures._boxes import active_cells, genz_rule, ndtr_diff
from ergodic_dso.measures._gauss2 import box_mass_chol2

__all__ = ["box_mass_full"]


def box_mass_full(means: Tensor, chol: Tensor, cells: Tensor, nodes: int = 24) -> Tensor:
    """Mass of ``N(m, L L^T)`` in a union of disjoint boxes by Genz's sequential conditioning.

    ``x = m + L z``: with ``z_1..z_{k-1}`` fixed, ``x_k`` in ``[lo_k, hi_k]`` bounds ``z_k`` to
    ``[a_k, b_k]``; the mass is ``E[prod_k (Phi(b_k) - Phi(a_k))]`` over ``z_k =
    Phi^{-1}(Phi(a_k) + u_k (Phi(b_k) - Phi(a_k)))``, ``u`` uniform on ``[0,1]^{d-1}``. The
    expectation is a tensor Gauss-Legendre rule with ``nodes`` points per axis for ``d <= 3``
    (exact in 1-D and smooth, hence very accurate, beyond), and a fixed scrambled Sobol set of
    4096 points for ``d > 3``. Differentiable in ``m`` and ``L``. Only the (point, cell) pairs
    whose mass can exceed ``eps^2`` are computed (see
    :func:`~ergodic_dso.measures._boxes.active_cells`); in 2-D the entries of ``L`` go to
    :func:`~ergodic_dso.measures._gauss2.box_mass_chol2` (the corner CDFs, not this
    conditioning).

    ``means (B, d)``, ``chol (B, d, d)``, ``cells (R, 2, d)``; returns ``(B,)``.
    """
    B, d = means.shape
    if d == 2:
        return box_mass_chol2(
            means[:, 0], means[:, 1], chol[:, 0, 0], chol[:, 1, 0], chol[:, 1, 1], cells, nodes
        )
    dtype, device = means.dtype, means.device
    R = cells.shape[0]
    out = torch.zeros(B, dtype=dtype, device=device)
    with torch.no_grad():
        std = torch.sqrt((chol * chol).sum(-1))  # (B, d): sqrt of the diagonal of L L^T
        idx = active_cells(means, std, cells)
    if idx.numel() == 0:
        return out
    b, r = idx // R, idx % R
    u, qw = genz_rule(d, nodes, dtype, device)
    eps = torch.finfo(dtype).eps
    L, c = chol[b], cells[r]  # (E, d, d), (E, 2, d)
    lo = (c[:, 0] - means[b]).unsqueeze(1)  # (E, 1, d)
    hi = (c[:, 1] - means[b]).unsqueeze(1)
    prob = None
    zs: list[Tensor] = []
    for k in range(d):
        shift = sum(L[:, None, k, j] * zs[j] for j in range(k)) if k else 0.0
        a = (lo[..., k] - shift) / L[:, None, k, k]
        bk = (hi[..., k] - shift) / L[:, None, k, k]
        mass = ndtr_diff(a, bk)
        prob = mass if prob is None else prob * mass
        if k < d - 1:
            p = (torch.special.ndtr(a) + u[None, :, k] * mass).clamp(eps, 1 - eps)
            zs.append(torch.special.ndtri(p))
    return out.index_add(0, b, prob @ qw)
