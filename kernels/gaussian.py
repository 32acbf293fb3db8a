"""Normalised Gaussian kernels and the closed-form integral of their products.

Bandwidth conventions (``kind``):

* ``"iso"``: ``H = s^2 I`` given by the *variance* ``s^2`` with shape ``(...)``;
* ``"diag"``: ``H = diag(v)`` given by the variances ``v`` with shape ``(..., d)``;
* ``"full"``: ``H`` itself, shape ``(..., d, d)``, symmetric positive definite.

All functions return log densities so that sums of many small terms can be taken with
``logsumexp``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

_LOG_2PI = math.log(2.0 * math.pi)
KINDS = ("iso", "diag", "full")


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")


def log_normal_pdf(diff: Tensor, cov: Tensor, kind: str = "full") -> Tensor:
    """Log density of a centred normal, ``log N(diff; 0, H)``.

    .. math:: \\log N(z; 0, H) = -\\tfrac12 (d \\log 2\\pi + \\log|H| + z^\\top H^{-1} z)

    Parameters
    ----------
    diff : Tensor (..., d)
        Points ``z``.
    cov : Tensor (...), (..., d) or (..., d, d)
        The covariance ``H`` in the form given by ``kind`` (broadcast against ``diff``).
    kind : {"iso", "diag", "full"}

    Returns
    -------
    Tensor (...)
    """
    _check_kind(kind)
    d = diff.shape[-1]
    if kind == "iso":
        sq = (diff * diff).sum(-1)
        return -0.5 * (d * (_LOG_2PI + torch.log(cov)) + sq / cov)
    if kind == "diag":
        return -0.5 * (d * _LOG_2PI + torch.log(cov).sum(-1) + (diff * diff / cov).sum(-1))
    chol = torch.linalg.cholesky(cov)
    batch = torch.broadcast_shapes(diff.shape[:-1], chol.shape[:-2])
    chol = chol.expand(*batch, d, d)
    z = torch.linalg.solve_triangular(chol, diff.expand(*batch, d).unsqueeze(-1), upper=False)
    maha = (z.squeeze(-1) ** 2).sum(-1)
    logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (d * _LOG_2PI + logdet + maha)


def log_gaussian_gram(x: Tensor, y: Tensor, cov: Tensor, kind: str = "iso") -> Tensor:
    """Gram matrix of the normalised Gaussian kernel, in log space.

    .. math:: K_{nm} = \\log N(x_n - y_m; 0, H)

    Parameters
    ----------
    x : Tensor (..., n, d)
    y : Tensor (..., m, d)
    cov : Tensor
        ``(...)`` for ``"iso"``, ``(..., d)`` for ``"diag"``, ``(..., d, d)`` for ``"full"``:
        one bandwidth matrix per batch element, shared by all pairs.
    kind : {"iso", "diag", "full"}

    Returns
    -------
    Tensor (..., n, m)
    """
    _check_kind(kind)
    if x.shape[-1] != y.shape[-1]:
        raise ValueError(f"x and y must have the same last dimension, got {x.shape} and {y.shape}")
    d = x.shape[-1]
    if kind == "iso":
        # |x - y|^2 expanded about a common centre (which leaves the differences unchanged
        # and avoids catastrophic cancellation far from the origin); clamp guards rounding.
        centre = 0.5 * (x.detach().mean(-2, keepdim=True) + y.detach().mean(-2, keepdim=True))
        x, y = x - centre, y - centre
        sq = (
            (x * x).sum(-1).unsqueeze(-1)
            + (y * y).sum(-1).unsqueeze(-2)
            - 2.0 * x @ y.transpose(-1, -2)
        ).clamp_min(0.0)
        c = cov.unsqueeze(-1).unsqueeze(-1)
        return -0.5 * (d * (_LOG_2PI + torch.log(c)) + sq / c)
    if kind == "diag":
        scale = cov.sqrt().unsqueeze(-2)
        xs, ys = x / scale, y / scale
        sq = ((xs.unsqueeze(-2) - ys.unsqueeze(-3)) ** 2).sum(-1)
        logdet = torch.log(cov).sum(-1).unsqueeze(-1).unsqueeze(-1)
        return -0.5 * (d * _LOG_2PI + logdet + sq)
    chol = torch.linalg.cholesky(cov)
    xw = torch.linalg.solve_triangular(chol, x.transpose(-1, -2), upper=False).transpose(-1, -2)
    yw = torch.linalg.solve_triangular(chol, y.transpose(-1, -2), upper=False).transpose(-1, -2)
    sq = ((xw.unsqueeze(-2) - yw.unsqueeze(-3)) ** 2).sum(-1)
    logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (d * _LOG_2PI + logdet.unsqueeze(-1).unsqueeze(-1) + sq)


def gaussian_gram(x: Tensor, y: Tensor, cov: Tensor, kind: str = "iso") -> Tensor:
    """Gram matrix ``K_nm = N(x_n - y_m; 0, H)``, shape ``(..., n, m)``.

    See :func:`log_gaussian_gram` for the arguments.
    """
    return log_gaussian_gram(x, y, cov, kind).exp()


def log_gaussian_product_integral(
    mean_a: Tensor, cov_a: Tensor, mean_b: Tensor, cov_b: Tensor, kind: str = "full"
) -> Tensor:
    """Log of the integral of a product of two Gaussian densities (closed form).

    .. math:: \\int N(x; a, A)\\, N(x; b, B)\\, dx = N(a - b; 0, A + B)

    This is the inner product of two Gaussian kernels, the building block of every overlap
    ``<p, q>`` between Gaussians, mixtures and kernel density surrogates.

    Parameters
    ----------
    mean_a, mean_b : Tensor (..., d)
    cov_a, cov_b : Tensor
        Covariances in the form given by ``kind`` (both the same kind), broadcastable.
    kind : {"iso", "diag", "full"}

    Returns
    -------
    Tensor (...)
    """
    return log_normal_pdf(mean_a - mean_b, cov_a + cov_b, kind)
