"""Stationary kernels on time for Gaussian-process trajectory priors.

Each kernel maps two time grids ``t1 (..., n)`` and ``t2 (..., m)`` to a covariance
matrix ``(..., n, m)`` with marginal variance ``variance`` and length scale ``ell``:

* squared exponential: ``k(r) = s^2 exp(-r^2 / (2 ell^2))``;
* Matern 5/2: ``k(r) = s^2 (1 + sqrt5 r/ell + 5 r^2 / (3 ell^2)) exp(-sqrt5 r / ell)``,

with ``r = |t1 - t2|``. Both are positive definite on any set of distinct times.
"""

from __future__ import annotations

import math
from typing import Protocol

import torch
from torch import Tensor


class TemporalKernel(Protocol):
    def __call__(
        self, t1: Tensor, t2: Tensor, lengthscale: float = 1.0, variance: float = 1.0
    ) -> Tensor: ...


def _distance(t1: Tensor, t2: Tensor, lengthscale: float) -> Tensor:
    if lengthscale <= 0:
        raise ValueError(f"lengthscale must be positive, got {lengthscale}")
    return (t1.unsqueeze(-1) - t2.unsqueeze(-2)).abs() / lengthscale


def squared_exponential(
    t1: Tensor, t2: Tensor, lengthscale: float = 1.0, variance: float = 1.0
) -> Tensor:
    """Squared exponential kernel ``s^2 exp(-|t1-t2|^2 / (2 ell^2))``, shape ``(..., n, m)``."""
    r = _distance(t1, t2, lengthscale)
    return variance * torch.exp(-0.5 * r * r)


def matern52(t1: Tensor, t2: Tensor, lengthscale: float = 1.0, variance: float = 1.0) -> Tensor:
    """Matern 5/2 kernel ``s^2 (1 + sqrt5 r + 5r^2/3) exp(-sqrt5 r)``, ``r = |t1-t2|/ell``."""
    r = _distance(t1, t2, lengthscale) * math.sqrt(5.0)
    return variance * (1.0 + r + r * r / 3.0) * torch.exp(-r)


TEMPORAL_KERNELS: dict[str, TemporalKernel] = {
    "se": squared_exponential,
    "matern52": matern52,
}
