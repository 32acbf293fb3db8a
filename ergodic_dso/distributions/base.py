"""The preference interface: one probability density per time step, for one agent.

:class:`Preference` asks its subclasses for their per-step Gaussian mixture form
(:class:`~ergodic_dso.distributions.components.Components`) and derives from it the moments
(intent = mean, flexibility = ``tr Cov``, Mardia's skewness and kurtosis), the density and
sampling. :func:`flexibility` is the paper's Definition 3 as a function.

Shapes: ``T`` steps, ``d`` dimensions.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import torch
from torch import Tensor

from ergodic_dso._validation import (
    ArgumentTypeError,
    as_float_tensor,
    check_coordinates,
    check_finite,
    check_instance,
    check_int,
    check_shape,
)
from ergodic_dso.distributions.components import Components, log_cross_kernel

__all__ = ["Preference", "flexibility"]

#: The allowed types of a preference argument, as messages name them.
PREFERENCE_TYPES = (
    "a Preference (GaussianPreference, ParticlePreference or GaussianMixturePreference)"
)


class Preference(ABC):
    """A preference: one probability density per time step, ``(T, d)`` space.

    Subclasses give :meth:`components`; moments, densities and sampling follow from it.
    """

    @abstractmethod
    def components(self) -> Components:
        """The per-step Gaussian mixture form, see :class:`Components`."""

    # -- shape and type ------------------------------------------------------------------
    @property
    @abstractmethod
    def T(self) -> int: ...

    @property
    @abstractmethod
    def d(self) -> int: ...

    @property
    @abstractmethod
    def dtype(self) -> torch.dtype: ...

    @property
    @abstractmethod
    def device(self) -> torch.device: ...

    @abstractmethod
    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None):
        """A copy with tensors moved to ``dtype`` and ``device``."""

    @abstractmethod
    def detach(self):
        """A copy whose tensors are detached from the autograd graph."""

    # -- moments ---------------------------------------------------------------------------
    def mean(self) -> Tensor:
        """Per-step mean (the intent), ``(T, d)``: ``sum_k w_k m_k``."""
        c = self.components()
        return (c.log_weights.exp().unsqueeze(-1) * c.means).sum(-2)

    def covariance(self) -> Tensor:
        """Per-step covariance ``(T, d, d)``: ``sum_k w_k (C_k + m_k m_k^T) - mu mu^T``."""
        c = self.components()
        w = c.log_weights.exp()
        mu = (w.unsqueeze(-1) * c.means).sum(-2)
        centred = c.means - mu.unsqueeze(-2)
        between = torch.einsum("tk,tki,tkj->tij", w, centred, centred)
        full = c.full_cov()
        within = full.squeeze(1) if full.shape[1] == 1 else torch.einsum("tk,tkij->tij", w, full)
        return within + between

    def flexibility(self) -> Tensor:
        """Flexibility ``tr Cov(P^t)`` per step, ``(T,)`` (paper, Definition 3)."""
        return torch.diagonal(self.covariance(), dim1=-2, dim2=-1).sum(-1)

    def skewness(self) -> Tensor:
        """Mardia's multivariate skewness per step, ``(T,)``.

        ``b1 = E[((X - mu)^T S^{-1} (X' - mu))^3]`` for independent ``X, X'``; zero for a
        Gaussian. Estimated from :meth:`_moment_sample` (see subclasses).
        """
        x, lw = self._moment_sample()
        z, w = self._whiten(x, lw)
        g = z @ z.transpose(-1, -2)  # (T, n, n)
        return torch.einsum("tn,tm,tnm->t", w, w, g**3)

    def kurtosis(self) -> Tensor:
        """Mardia's multivariate kurtosis per step, ``(T,)``: ``b2 = E[((X-mu)^T S^{-1}
        (X-mu))^2]``; ``d (d + 2)`` for a Gaussian."""
        x, lw = self._moment_sample()
        z, w = self._whiten(x, lw)
        return (w * ((z * z).sum(-1)) ** 2).sum(-1)

    def _moment_sample(self) -> tuple[Tensor, Tensor]:
        """Weighted points ``(T, n, d)``, ``(T, n)`` on which Mardia's measures are computed.

        The default draws a fixed-seed sample of 4096 points from the density.
        """
        g = torch.Generator(device="cpu").manual_seed(0)
        x = self.sample(4096, generator=g)
        return x, torch.full(x.shape[:-1], -math.log(x.shape[1]), dtype=x.dtype, device=x.device)

    @staticmethod
    def _whiten(x: Tensor, lw: Tensor) -> tuple[Tensor, Tensor]:
        w = lw.exp()
        mu = (w.unsqueeze(-1) * x).sum(-2, keepdim=True)
        c = x - mu
        cov = torch.einsum("tn,tni,tnj->tij", w, c, c)
        chol = torch.linalg.cholesky(cov)
        z = torch.linalg.solve_triangular(chol, c.transpose(-1, -2), upper=False).transpose(-1, -2)
        return z, w

    # -- densities and sampling ------------------------------------------------------------
    def log_prob(self, x: Tensor) -> Tensor:
        """Log density of each step's distribution at points ``x (T, M, d)``, ``(T, M)``.

        ``log p^t(x) = logsumexp_k (log w_k + log N(x; m_k, C_k))``. The points must be
        finite and within the coordinates the constructors take (``ValueError`` otherwise:
        their squared distances must be finite, see
        :func:`~ergodic_dso._validation.check_coordinates`).
        """
        x = as_float_tensor("x", x, dtype=self.dtype, device=self.device)
        if x.dim() == 2 and x.shape[0] == self.T and self.d == 1:
            x = x.unsqueeze(-1)
        check_shape("x", x, (self.T, None, self.d), "(T, M, d)")
        check_finite("x", x)
        check_coordinates("x", x)
        c = self.components()
        pts = Components(
            x,
            torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device),
            torch.zeros(self.T, 1, dtype=x.dtype, device=x.device),
            "iso",
        )
        # expanded about the components (their median): a query point far from them is
        # exact on its own and does not cost the others their precision
        centre = c.means.detach().median(1, keepdim=True).values
        lk = log_cross_kernel(pts, c, centre=centre)
        return torch.logsumexp(c.log_weights[:, None, :] + lk, -1)

    def prob(self, x: Tensor) -> Tensor:
        """Density at ``x (T, M, d)``, ``(T, M)``."""
        return self.log_prob(x).exp()

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` independent draws from each step's distribution, ``(T, n, d)``.

        Steps are sampled independently (the per-step marginals); for whole trajectory
        samples see :meth:`ParticlePreference.from_preference`. Uses ``generator`` (a CPU
        ``torch.Generator``) for every random draw, so fix its seed for reproducibility.
        """
        check_int("n", n, 1)
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ArgumentTypeError(
                f"generator must be a torch.Generator, got {type(generator).__name__}"
            )
        c = self.components()
        T, K, d = c.means.shape
        idx = torch.multinomial(c.log_weights.exp().cpu().float(), n, True, generator=generator)
        idx = idx.to(self.device)
        # Drawn in float64 and cast, so that one seed gives the same draws in every dtype
        # (torch's float32 and float64 normal streams differ).
        z = torch.randn(T, n, d, generator=generator, dtype=torch.float64)
        z = z.to(dtype=self.dtype, device=self.device)
        m = torch.gather(c.means, 1, idx[..., None].expand(T, n, d))
        if c.kind == "iso":
            var = c.cov if c.cov.shape[1] == 1 else torch.gather(c.cov, 1, idx)
            return m + var.sqrt().unsqueeze(-1) * z
        chol = torch.linalg.cholesky(c.cov)
        if chol.shape[1] != 1:
            chol = torch.gather(chol, 1, idx[..., None, None].expand(T, n, d, d))
        return m + (chol @ z.unsqueeze(-1)).squeeze(-1)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(T={self.T}, d={self.d}, dtype={self.dtype})"


def flexibility(p: Preference) -> Tensor:
    """Flexibility ``tr Cov(P^t)`` per step, ``(T,)`` (paper, Definition 3)."""
    check_preference("p", p)
    return p.flexibility()


def check_preference(name: str, value: object) -> None:
    """Raise ``TypeError`` unless ``value`` is a :class:`Preference`."""
    check_instance(name, value, Preference, PREFERENCE_TYPES)
