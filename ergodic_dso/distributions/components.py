"""The common form of every preference: a per-step Gaussian mixture, and its cross kernel.

:class:`Components` holds ``P^t = sum_k w_k^t N(m_k^t, C_k^t)`` for ``t = 1..T``;
:func:`log_cross_kernel` gives ``log N(m_k - n_l; 0, A_k + B_l + extra I)`` for all component
pairs of two such mixtures, the closed form behind every density, overlap and divergence.

Shapes: ``T`` steps, ``K`` components, ``d`` dimensions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

import kernels

__all__ = ["Components", "log_cross_kernel"]


@dataclass(frozen=True)
class Components:
    """A per-step Gaussian mixture, the common form of every preference.

    Attributes
    ----------
    means : Tensor (T, K, d)
    log_weights : Tensor (T, K), normalised: ``logsumexp(log_weights, -1) == 0``.
    cov : Tensor
        ``(T, K', d, d)`` if ``kind == "full"``, ``(T, K')`` variances if ``kind == "iso"``
        (covariance ``cov * I``); ``K'`` is ``K`` or ``1`` (shared by all components).
    kind : {"full", "iso"}
    """

    means: Tensor
    log_weights: Tensor
    cov: Tensor
    kind: Literal["full", "iso"]

    def full_cov(self) -> Tensor:
        """Covariances as full matrices, ``(T, K', d, d)``."""
        if self.kind == "full":
            return self.cov
        d = self.means.shape[-1]
        eye = torch.eye(d, dtype=self.cov.dtype, device=self.cov.device)
        return self.cov[..., None, None] * eye


def log_cross_kernel(
    a: Components,
    b: Components,
    extra_var: float | Tensor = 0.0,
    centre: Tensor | None = None,
) -> Tensor:
    """``log N(m_k - n_l; 0, A_k + B_l + extra I)`` for all component pairs, ``(T, Ka, Kb)``.

    ``extra_var`` is a scalar or per-step ``(T,)`` variance added isotropically (a Gaussian
    collision kernel of width ``rho`` adds ``rho^2``). Two isotropic sets are compared by
    the expansion ``|m|^2 + |n|^2 - 2 m.n`` about a common centre ``(T, 1, d)``, by default
    the mean of the two sets' means; ``centre`` gives another (its rounding error is relative
    to the squared distances from it).
    """
    extra = torch.as_tensor(extra_var, dtype=a.means.dtype, device=a.means.device)
    if extra.dim() == 1:
        extra = extra[:, None, None]
    if a.kind == "iso" and b.kind == "iso":
        d = a.means.shape[-1]
        # |m - n|^2 expanded, about a common centre: the shift leaves the differences (and the
        # gradients) unchanged but keeps the expansion from cancelling catastrophically when
        # the points sit far from the origin (float32 positions of metres, bandwidths of cm).
        if centre is None:
            centre = 0.5 * (
                a.means.detach().mean(1, keepdim=True) + b.means.detach().mean(1, keepdim=True)
            )
        am, bm = a.means - centre, b.means - centre
        # (squared norms summed over the d coordinates one by one: a reduction over a last
        # axis of 2 is slow)
        na = sum(am[..., k] * am[..., k] for k in range(d))  # (T, Ka)
        nb = sum(bm[..., k] * bm[..., k] for k in range(d))
        ca, cb = a.cov, b.cov
        grad = torch.is_grad_enabled() and any(
            x.requires_grad for x in (a.means, b.means, ca, cb)
        )
        if not grad and bool((ca == ca[:, :1]).all()) and bool((cb == cb[:, :1]).all()):
            var = ca[:, :1, None] + cb[:, None, :1] + extra  # one per step: (T, 1, 1)
        else:
            var = ca[:, :, None] + cb[:, None, :] + extra  # (T, Ka', Kb')
        sq = na[:, :, None] + nb[:, None, :]
        if grad:
            sq = (sq - 2.0 * am @ bm.transpose(-1, -2)).clamp_min(0.0)
            return -0.5 * (d * (math.log(2 * math.pi) + torch.log(var)) + sq / var)
        # no graph: the same operations in place on the one (T, Ka, Kb) buffer (fresh
        # buffers of this size cost as much in page faults as the arithmetic)
        sq.baddbmm_(2.0 * am, bm.transpose(-1, -2), alpha=-1.0).clamp_min_(0.0).div_(var)
        return sq.add_(d * (math.log(2 * math.pi) + torch.log(var))).mul_(-0.5)
    d = a.means.shape[-1]
    eye = torch.eye(d, dtype=a.means.dtype, device=a.means.device)
    cov = a.full_cov()[:, :, None] + b.full_cov()[:, None, :]
    cov = cov + extra[..., None, None] * eye if extra.dim() else cov + extra * eye
    diff = a.means[:, :, None, :] - b.means[:, None, :, :]  # (T, Ka, Kb, d)
    return kernels.log_normal_pdf(diff, cov, kind="full")
