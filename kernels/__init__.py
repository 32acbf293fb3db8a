"""Positive-definite kernels for density surrogates and trajectory priors.

Everything here is batched over leading dimensions and differentiable in PyTorch.

* :mod:`kernels.gaussian`: the normalised Gaussian kernel ``N(x - y; 0, H)`` with isotropic,
  diagonal or full bandwidth, its Gram matrices, and the closed-form integral of a product
  of two Gaussian kernels, ``int N(x; a, A) N(x; b, B) dx = N(a - b; 0, A + B)``.
* :mod:`kernels.bandwidth`: bandwidth rules (Scott, Silverman), weighted by the effective
  sample size ``(sum w)^2 / sum w^2``.
* :mod:`kernels.temporal`: stationary kernels on time (squared exponential, Matern 5/2) for
  Gaussian-process trajectory priors.

Note: another PyPI project also installs an import package called ``kernels``; the two
cannot share an environment.
"""

from kernels.bandwidth import BANDWIDTH_RULES, effective_sample_size, scott, silverman
from kernels.gaussian import (
    gaussian_gram,
    log_gaussian_gram,
    log_gaussian_product_integral,
    log_normal_pdf,
)
from kernels.temporal import TEMPORAL_KERNELS, TemporalKernel, matern52, squared_exponential

__all__ = [
    "BANDWIDTH_RULES",
    "TEMPORAL_KERNELS",
    "TemporalKernel",
    "effective_sample_size",
    "gaussian_gram",
    "log_gaussian_gram",
    "log_gaussian_product_integral",
    "log_normal_pdf",
    "matern52",
    "scott",
    "silverman",
    "squared_exponential",
]
