"""The aggregated constraint in log form, shared by every evaluator.

With ``r_k = <P_i^t, P_j^t> / b_ij^t`` (pairs and steps, given as ``log r_k``) and ``u_l =
P_i^t(W) / p_wall`` (agents and steps), the paper's single constraint
``(sum_k r_k + sum_l u_l) / budget <= 1`` is evaluated as

.. math:: g = \\log\\Big(\\sum_k r_k + \\sum_l u_l\\Big) - \\log(\\text{budget})
          = m + \\log s - \\log(\\text{budget}),
          \\qquad s = \\sum_k e^{\\log r_k - m} + e^{-m} \\sum_l u_l,

with the shift ``m = max(max_k log r_k, log max(sum_l u_l, tiny))`` (a constant of the
evaluation, so ``s >= 1`` whenever a term reaches it). The ratios of a tight bound span
hundreds of orders of magnitude (a bound of ``1e-300`` against overlaps of ``1e-30``): their
sum overflows in float32 and float64 where the log-sum does not. Its gradient is
``dg / dlog r_k = e^{log r_k - m} / s`` and ``dg / du_l = e^{-m} / s`` (zero where ``s`` is
below ``tiny``, everything underflowed: the constraint is then met by hundreds of nats).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["log_total", "log_total_vjp"]


def log_total(
    log_ratios: Tensor | None, wall_ratios: Tensor | None
) -> tuple[Tensor, Tensor, Tensor]:
    """``(log(sum exp(log_ratios) + sum wall_ratios), m, s)`` (see the module docstring): the
    log of the total, the shift ``m ()`` (no gradient) and the scaled sum ``s ()``.

    ``log_ratios`` ``(K,)`` (may hold ``-inf``) and ``wall_ratios`` ``(L,)`` (``>= 0``),
    either ``None`` or empty; not both ``None``.
    """
    ref = log_ratios if log_ratios is not None else wall_ratios
    fi = torch.finfo(ref.dtype)
    zero = torch.zeros((), dtype=ref.dtype, device=ref.device)
    wall_sum = wall_ratios.sum() if wall_ratios is not None else zero
    has_pairs = log_ratios is not None and log_ratios.numel() > 0
    with torch.no_grad():
        m = torch.log(wall_sum.detach().clamp_min(fi.tiny))
        if has_pairs:
            m = torch.maximum(m, log_ratios.detach().max())
        m = m.clamp(max=fi.max)  # an infinite ratio gives an infinite total, not NaN
    s = wall_sum * torch.exp(-m)
    if has_pairs:
        s = s + torch.exp(log_ratios - m).sum()
    return m + torch.log(s.clamp_min(fi.tiny)), m, s


def log_total_vjp(
    w: Tensor, log_ratios: Tensor | None, wall_ratios: Tensor | None
) -> tuple[Tensor | None, Tensor | None]:
    """The upstream gradients ``(w dg / dlog_ratios, w dg / dwall_ratios)`` of
    :func:`log_total`'s first output at the weight ``w ()`` (``None`` for an argument that is
    ``None``), without autograd: ``w e^{log r_k - m} / s`` and ``w e^{-m} / s``."""
    with torch.no_grad():
        _, m, s = log_total(log_ratios, wall_ratios)
        ref = log_ratios if log_ratios is not None else wall_ratios
        tiny = torch.finfo(ref.dtype).tiny
        scale = torch.where(s > tiny, w / s.clamp_min(tiny), torch.zeros_like(s))
        g_r = None if log_ratios is None else scale * torch.exp(log_ratios - m)
        g_u = None if wall_ratios is None else (scale * torch.exp(-m)).expand_as(wall_ratios)
    return g_r, g_u
