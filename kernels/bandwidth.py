"""Bandwidth rules for Gaussian kernel density estimates.

Both rules return the kernel's *standard deviation* ``h`` for an isotropic kernel
``N(x; x_n, h^2 I)`` fitted to a weighted sample, using the effective sample size

.. math:: n_{\\mathrm{eff}} = \\frac{(\\sum_n w_n)^2}{\\sum_n w_n^2}

in place of ``n``, and the sample's spread ``sigma = sqrt(tr(Cov) / d)``.

* Scott (1992): ``h = sigma * n_eff^{-1/(d+4)}``;
* Silverman (1986): ``h = sigma * (4 / ((d + 2) n_eff))^{1/(d+4)}``.

These rules target density estimation (minimum mean integrated squared error). For the
coupling problem they over-smooth: the kernel inflates every overlap, so the solver's
default is a much smaller bandwidth (see ``ergodic_dso.distributions.particles``).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor


def effective_sample_size(log_weights: Tensor) -> Tensor:
    """Kish's effective sample size from log-weights, ``(sum w)^2 / sum w^2``.

    Parameters
    ----------
    log_weights : Tensor (..., n)
        Unnormalised log-weights.

    Returns
    -------
    Tensor (...)
    """
    return torch.exp(
        2.0 * torch.logsumexp(log_weights, -1) - torch.logsumexp(2.0 * log_weights, -1)
    )


def _weighted_spread(x: Tensor, log_weights: Tensor | None) -> tuple[Tensor, Tensor]:
    """Return ``(sigma (...), n_eff (...))`` of a weighted sample ``x (..., n, d)``."""
    n, d = x.shape[-2], x.shape[-1]
    if log_weights is None:
        log_weights = torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device)
    w = torch.softmax(log_weights, -1)
    mean = (w.unsqueeze(-1) * x).sum(-2, keepdim=True)
    var = (w.unsqueeze(-1) * (x - mean) ** 2).sum((-2, -1)) / d
    n_eff = effective_sample_size(log_weights)
    # Unbiased-style correction of the weighted variance (reduces to n / (n - 1)).
    corr = torch.where(n_eff > 1.0, n_eff / (n_eff - 1.0).clamp_min(1e-12), torch.ones_like(n_eff))
    del n
    return torch.sqrt(var * corr), n_eff


def scott(x: Tensor, log_weights: Tensor | None = None) -> Tensor:
    """Scott's rule, ``h = sigma * n_eff^{-1/(d+4)}``.

    Parameters
    ----------
    x : Tensor (..., n, d)
    log_weights : Tensor (..., n), optional

    Returns
    -------
    Tensor (...): the kernel standard deviation.
    """
    d = x.shape[-1]
    sigma, n_eff = _weighted_spread(x, log_weights)
    return sigma * n_eff ** (-1.0 / (d + 4))


def silverman(x: Tensor, log_weights: Tensor | None = None) -> Tensor:
    """Silverman's rule, ``h = sigma * (4 / ((d + 2) n_eff))^{1/(d+4)}``.

    Parameters
    ----------
    x : Tensor (..., n, d)
    log_weights : Tensor (..., n), optional

    Returns
    -------
    Tensor (...): the kernel standard deviation.
    """
    d = x.shape[-1]
    sigma, n_eff = _weighted_spread(x, log_weights)
    return sigma * (4.0 / ((d + 2) * n_eff)) ** (1.0 / (d + 4))


BANDWIDTH_RULES: dict[str, Callable[[Tensor, Tensor | None], Tensor]] = {
    "scott": scott,
    "silverman": silverman,
}
