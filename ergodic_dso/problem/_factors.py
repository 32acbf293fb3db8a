"""Raw Cholesky factors, the unconstrained form of a Gaussian agent's spread.

A raw factor ``R (..., d, d)`` holds the strict lower triangle of ``L`` and ``log diag L``:
``L = tril(R, -1) + diag(exp(diag R))``, so every ``R`` is a valid factor.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

LOG_2PI = math.log(2 * math.pi)


def raw_from_chol(chol: Tensor) -> Tensor:
    """The raw factor ``(..., d, d)`` of a Cholesky factor ``L``: ``tril(L, -1) + diag(log
    diag L)``."""
    raw = torch.tril(chol, -1)
    return raw + torch.diag_embed(torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)))


def chol_from_raw(raw: Tensor) -> Tensor:
    """The Cholesky factor ``tril(R, -1) + diag(exp(diag R))`` of a raw factor ``R``."""
    return torch.tril(raw, -1) + torch.diag_embed(torch.exp(torch.diagonal(raw, dim1=-2, dim2=-1)))


def factor2(R: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Entries of ``L = [[l0, 0], [l1, l2]]`` from raw factors ``R (..., 2, 2)``:
    ``l0 = exp(R00)``, ``l1 = R10``, ``l2 = exp(R11)``, and ``log det L = R00 + R11``."""
    r00, _, r10, r11 = R.flatten(-2).unbind(-1)
    return torch.exp(r00), r10, torch.exp(r11), r00 + r11
