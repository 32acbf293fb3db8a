"""Preference distributions: one density per time step, for one agent.

Three representations, all of which are Gaussian mixtures at every step (that is what makes
every overlap a closed form):

* :class:`GaussianPreference`: ``P^t = N(mu^t, Sigma^t)``; intent = the means, flexibility =
  ``tr Sigma^t`` (paper, Definitions 1 to 3).
* :class:`ParticlePreference`: a weighted particle set ``{(x_n^t, w_n^t)}`` per step with the
  kernel density surrogate ``p^t(x) = sum_n w_n^t N(x; x_n^t, h_t^2 I)``. Particle ``n`` at
  successive steps is one trajectory sample. Weights are stored as log-weights.
* :class:`GaussianMixturePreference`: ``P^t = sum_k pi_k^t N(m_k^t, C_k^t)``, the multimodal
  prior ("left or right of the pillar").

Shapes: ``T`` steps, ``d`` dimensions (any ``d >= 1``), ``N`` particles, ``K`` components.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

import kernels
from ergodic_dso._validation import (
    as_float_tensor,
    check_finite,
    check_positive,
    check_shape,
    check_spd,
)

__all__ = [
    "Components",
    "GaussianMixturePreference",
    "GaussianPreference",
    "ParticlePreference",
    "Preference",
    "flexibility",
    "gaussian_process_noise",
    "straight_line_intent",
]

# Default bandwidth of particle sets made from a prior, as a fraction of the prior's spread
# sqrt(tr Cov / d). Scott's rule over-smooths and inflates every overlap, which limits how
# well a preference can make room (DESIGN.md section 2): 22 % above the exact optimum with
# Scott's bandwidth versus 2 % at a tenth of the spread, on a 1-D reference problem.
PRIOR_BANDWIDTH_FRACTION = 0.1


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


def log_cross_kernel(a: Components, b: Components, extra_var: float | Tensor = 0.0) -> Tensor:
    """``log N(m_k - n_l; 0, A_k + B_l + extra I)`` for all component pairs, ``(T, Ka, Kb)``.

    ``extra_var`` is a scalar or per-step ``(T,)`` variance added isotropically (a Gaussian
    collision kernel of width ``rho`` adds ``rho^2``).
    """
    extra = torch.as_tensor(extra_var, dtype=a.means.dtype, device=a.means.device)
    if extra.dim() == 1:
        extra = extra[:, None, None]
    if a.kind == "iso" and b.kind == "iso":
        d = a.means.shape[-1]
        # |m - n|^2 expanded, about a common centre: the shift leaves the differences (and the
        # gradients) unchanged but keeps the expansion from cancelling catastrophically when
        # the points sit far from the origin (float32 positions of metres, bandwidths of cm).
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

        ``log p^t(x) = logsumexp_k (log w_k + log N(x; m_k, C_k))``.
        """
        x = as_float_tensor("x", x, dtype=self.dtype, device=self.device)
        if x.dim() == 2 and x.shape[0] == self.T and self.d == 1:
            x = x.unsqueeze(-1)
        check_shape("x", x, (self.T, None, self.d), "(T, M, d)")
        c = self.components()
        pts = Components(
            x,
            torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device),
            torch.zeros(self.T, 1, dtype=x.dtype, device=x.device),
            "iso",
        )
        return torch.logsumexp(c.log_weights[:, None, :] + log_cross_kernel(pts, c), -1)

    def prob(self, x: Tensor) -> Tensor:
        """Density at ``x (T, M, d)``, ``(T, M)``."""
        return self.log_prob(x).exp()

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` independent draws from each step's distribution, ``(T, n, d)``.

        Steps are sampled independently (the per-step marginals); for whole trajectory
        samples see :meth:`ParticlePreference.from_preference`. Uses ``generator`` (a CPU
        ``torch.Generator``) for every random draw, so fix its seed for reproducibility.
        """
        if n < 1:
            raise ValueError(f"n must be a positive integer, got {n}")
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


def _check_T_d(name: str, t: Tensor, min_dim: int) -> None:
    if t.dim() < min_dim:
        raise ValueError(
            f"{name} must have at least {min_dim} dimensions, got shape {tuple(t.shape)}"
        )


class GaussianPreference(Preference):
    """Gaussian preference ``P^t = N(mean[t], cov[t])``.

    Parameters
    ----------
    mean : Tensor (T, d)
        The intent.
    cov : Tensor (T, d, d)
        Symmetric positive definite covariances; ``tr cov[t]`` is the flexibility.
    validate : bool
        Check shapes, finiteness, symmetry and positive definiteness (default ``True``).

    Examples
    --------
    >>> p = GaussianPreference(torch.zeros(3, 2), 0.1 * torch.eye(2).expand(3, 2, 2))
    >>> p.flexibility()
    tensor([0.2000, 0.2000, 0.2000])
    """

    def __init__(
        self, mean: Tensor, cov: Tensor, *, validate: bool = True, _chol: Tensor | None = None
    ) -> None:
        mean = as_float_tensor("mean", mean)
        cov = as_float_tensor("cov", cov, dtype=mean.dtype, device=mean.device)
        if validate:
            _check_T_d("mean", mean, 2)
            check_shape("mean", mean, (None, None), "(T, d)")
            T, d = mean.shape
            check_shape("cov", cov, (T, d, d), "(T, d, d)")
            check_finite("mean", mean)
            _chol = check_spd("cov", cov)
        self._mean = mean
        self._cov = cov
        self._chol = _chol

    @classmethod
    def from_cholesky(cls, mean: Tensor, chol: Tensor) -> GaussianPreference:
        """Build from a lower-triangular factor ``L`` with ``cov = L L^T`` (no checks)."""
        return cls(mean, chol @ chol.transpose(-1, -2), validate=False, _chol=chol)

    @classmethod
    def straight_line(
        cls,
        start: Tensor,
        goal: Tensor,
        speed: float,
        dt: float,
        T: int,
        std: float = 0.3,
        diffusion: float = 0.0,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> GaussianPreference:
        """Open-space prior: straight-line intent and an isotropic spread growing with time.

        ``mean[t] = start + min(speed (t+1) dt, |goal - start|) u``, ``u`` the unit direction;
        ``cov[t] = (std^2 + diffusion (t+1) dt) I``.

        Parameters
        ----------
        start, goal : Tensor (d,)
        speed : float, preferred speed (m/s), > 0
        dt : float, step length (s), > 0
        T : int, number of steps, >= 1
        std : float, spread at ``t = 0`` (m), > 0
        diffusion : float, growth of the variance per second (m^2/s), >= 0
        """
        mean = straight_line_intent(start, goal, speed, dt, T, dtype=dtype, device=device)
        if std <= 0:
            raise ValueError(f"std must be positive, got {std}")
        if diffusion < 0:
            raise ValueError(f"diffusion must be non-negative, got {diffusion}")
        d = mean.shape[-1]
        t = torch.arange(1, T + 1, dtype=mean.dtype, device=mean.device) * dt
        var = std**2 + diffusion * t
        eye = torch.eye(d, dtype=mean.dtype, device=mean.device)
        return cls(mean, var[:, None, None] * eye)

    def components(self) -> Components:
        lw = torch.zeros(self.T, 1, dtype=self.dtype, device=self.device)
        return Components(self._mean.unsqueeze(1), lw, self._cov.unsqueeze(1), "full")

    @property
    def cholesky(self) -> Tensor:
        """Lower Cholesky factor of the covariances, ``(T, d, d)``."""
        if self._chol is None:
            self._chol = torch.linalg.cholesky(self._cov)
        return self._chol

    @property
    def T(self) -> int:
        return self._mean.shape[0]

    @property
    def d(self) -> int:
        return self._mean.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self._mean.dtype

    @property
    def device(self) -> torch.device:
        return self._mean.device

    def mean(self) -> Tensor:
        return self._mean

    def covariance(self) -> Tensor:
        return self._cov

    def skewness(self) -> Tensor:
        """Mardia skewness of a Gaussian: exactly zero, ``(T,)``."""
        return torch.zeros(self.T, dtype=self.dtype, device=self.device)

    def kurtosis(self) -> Tensor:
        """Mardia kurtosis of a Gaussian: exactly ``d (d + 2)``, ``(T,)``."""
        return torch.full(
            (self.T,), float(self.d * (self.d + 2)), dtype=self.dtype, device=self.device
        )

    def to(self, dtype=None, device=None) -> GaussianPreference:
        chol = None if self._chol is None else self._chol.to(dtype=dtype, device=device)
        return GaussianPreference(
            self._mean.to(dtype=dtype, device=device),
            self._cov.to(dtype=dtype, device=device),
            validate=False,
            _chol=chol,
        )

    def detach(self) -> GaussianPreference:
        # the factor is kept: a spread narrowed to ~1e-8 m has a covariance whose Cholesky
        # factorisation fails to rounding, while its factor is exact
        chol = None if self._chol is None else self._chol.detach()
        return GaussianPreference(self._mean.detach(), self._cov.detach(), validate=False,
                                  _chol=chol)


class ParticlePreference(Preference):
    """Weighted particle sets with a Gaussian kernel density surrogate.

    .. math:: p^t(x) = \\sum_{n=1}^N w_n^t\\, N(x; x_n^t, h_t^2 I)

    Parameters
    ----------
    particles : Tensor (T, N, d)
        Particle ``n`` at successive steps is one trajectory sample.
    log_weights : Tensor (T, N), optional
        Log-weights; ``None`` means uniform. They must normalise
        (``logsumexp = 0`` per step) unless ``normalize=True``. ``-inf`` (zero weight) is
        allowed, NaN and ``+inf`` are not.
    bandwidth : float, Tensor (T,), {"scott", "silverman"} or None
        The kernel's standard deviation ``h_t``, one for all steps or one per step.
        ``None`` uses Scott's rule with the effective sample size, per step.
    normalize : bool
        Normalise ``log_weights`` instead of checking them.
    validate : bool
        Run the checks (default ``True``).
    """

    def __init__(
        self,
        particles: Tensor,
        log_weights: Tensor | None = None,
        bandwidth: float | Tensor | str | None = None,
        *,
        normalize: bool = False,
        validate: bool = True,
    ) -> None:
        x = as_float_tensor("particles", particles)
        if validate:
            check_shape("particles", x, (None, None, None), "(T, N, d)")
            check_finite("particles", x)
        T, N, _ = x.shape
        if log_weights is None:
            lw = torch.full((T, N), -math.log(N), dtype=x.dtype, device=x.device)
        else:
            lw = as_float_tensor("log_weights", log_weights, dtype=x.dtype, device=x.device)
            if validate:
                check_shape("log_weights", lw, (T, N), "(T, N)")
                check_finite("log_weights", lw, allow_neg_inf=True)
                if bool(torch.isneginf(lw).all(-1).any()):
                    raise ValueError("log_weights must give each step at least one positive weight")
            if normalize:
                lw = lw - torch.logsumexp(lw, -1, keepdim=True)
            elif validate:
                tot = torch.logsumexp(lw, -1)
                tol = 1e-4 if x.dtype in (torch.float32, torch.float16, torch.bfloat16) else 1e-8
                if bool((tot.abs() > tol).any()):
                    raise ValueError(
                        "log_weights must normalise (weights sum to 1 per step); the worst "
                        f"step sums to {float(tot.abs().max().exp()):.6g}. Pass normalize=True "
                        "to normalise them."
                    )
        self._x = x
        self._lw = lw
        self._h = self._resolve_bandwidth(bandwidth, validate)

    def _resolve_bandwidth(self, bandwidth, validate: bool) -> Tensor:
        T = self._x.shape[0]
        if bandwidth is None:
            bandwidth = "scott"
        if isinstance(bandwidth, str):
            if bandwidth not in kernels.BANDWIDTH_RULES:
                raise ValueError(
                    f"bandwidth must be a number, a (T,) tensor or one of "
                    f"{sorted(kernels.BANDWIDTH_RULES)}, got {bandwidth!r}"
                )
            h = kernels.BANDWIDTH_RULES[bandwidth](self._x.detach(), self._lw.detach())
            # A degenerate step (all particles on one point) gets a tiny positive bandwidth.
            return h.clamp_min(torch.finfo(self._x.dtype).eps ** 0.5)
        h = as_float_tensor("bandwidth", bandwidth, dtype=self._x.dtype, device=self._x.device)
        if h.dim() == 0:
            h = h.expand(T)
        if validate:
            check_shape("bandwidth", h, (T,), "(T,)")
            check_positive("bandwidth", h)
        return h

    @classmethod
    def from_preference(
        cls,
        prior: Preference,
        n: int,
        generator: torch.Generator | None = None,
        bandwidth: float | Tensor | str | None = "prior",
        lengthscale: float | None = 1.0,
        dt: float = 0.2,
        kernel: str = "se",
    ) -> ParticlePreference:
        """Trajectory samples of a Gaussian or Gaussian-mixture prior.

        Each particle picks one mixture component for its whole trajectory and follows
        ``x_n^t = m_k^t + L_k^t z_n^t`` with ``L_k^t L_k^{tT} = C_k^t`` and standard normal
        noise ``z_n`` correlated in time by a temporal kernel of length scale ``lengthscale``
        seconds (``None``: independent steps). Every step's marginal is therefore the
        prior's. The weights are uniform when the prior's mixture weights are the same at
        every step (always so for a Gaussian); otherwise components are drawn by the
        time-averaged weights ``pi_bar_k`` and weighted by ``pi_k^t / pi_bar_k`` per step.

        Parameters
        ----------
        prior : GaussianPreference or GaussianMixturePreference
        n : int, number of particles
        generator : torch.Generator, optional, for reproducible draws
        bandwidth : float, Tensor (T,), "prior", "scott", "silverman" or None
            ``"prior"`` (default) is ``0.1 * sqrt(tr Cov(prior^t) / d)`` per step, a small
            kernel that keeps overlaps close to those of the prior itself.
        lengthscale : float or None, temporal correlation length (s)
        dt : float, step length (s), used with ``lengthscale``
        kernel : {"se", "matern52"}
        """
        if isinstance(prior, ParticlePreference):
            raise ValueError("prior must be Gaussian or a Gaussian mixture to sample trajectories")
        c = prior.components()
        T, K, d = c.means.shape
        full = c.full_cov().expand(T, K, d, d)
        chol = torch.linalg.cholesky(full)
        # One component per trajectory. With the same mixture weights at every step they are
        # drawn by those weights and the particles are uniformly weighted; with weights that
        # change over time they are drawn by the time-averaged weights pi_bar and particle n
        # (component k) carries the importance weight pi_k^t / pi_bar_k at step t, so that
        # every step's weighted marginal is still the prior's.
        constant = bool((c.log_weights == c.log_weights[:1]).all())
        w_bar = c.log_weights[0].exp() if constant else c.log_weights.exp().mean(0)
        comp = torch.multinomial(w_bar.detach().cpu().float(), n, True, generator=generator)
        comp = comp.to(prior.device)
        lw = None if constant else (c.log_weights - torch.log(w_bar))[:, comp]
        z = gaussian_process_noise(T, n, d, dt, lengthscale, kernel, generator, prior.dtype)
        z = z.to(prior.device)
        m = c.means[:, comp]  # (T, n, d)
        L = chol[:, comp]  # (T, n, d, d)
        x = m + (L @ z.unsqueeze(-1)).squeeze(-1)
        if isinstance(bandwidth, str) and bandwidth == "prior":
            bandwidth = PRIOR_BANDWIDTH_FRACTION * torch.sqrt(prior.flexibility() / d)
        return cls(x, lw, bandwidth, normalize=lw is not None)

    def components(self) -> Components:
        return Components(self._x, self._lw, (self._h**2).unsqueeze(-1), "iso")

    @property
    def particles(self) -> Tensor:
        """``(T, N, d)``"""
        return self._x

    @property
    def log_weights(self) -> Tensor:
        """Normalised log-weights ``(T, N)``."""
        return self._lw

    @property
    def weights(self) -> Tensor:
        """Weights ``(T, N)``, ``exp(log_weights)``."""
        return self._lw.exp()

    @property
    def bandwidth(self) -> Tensor:
        """Kernel standard deviation per step, ``(T,)``."""
        return self._h

    @property
    def N(self) -> int:
        return self._x.shape[1]

    @property
    def T(self) -> int:
        return self._x.shape[0]

    @property
    def d(self) -> int:
        return self._x.shape[2]

    @property
    def dtype(self) -> torch.dtype:
        return self._x.dtype

    @property
    def device(self) -> torch.device:
        return self._x.device

    def effective_sample_size(self) -> Tensor:
        """Kish's ``1 / sum_n w_n^2`` per step, ``(T,)``."""
        return kernels.effective_sample_size(self._lw)

    def with_weights(self, log_weights: Tensor, normalize: bool = True) -> ParticlePreference:
        """Same particles and bandwidth, new log-weights ``(T, N)`` (normalised by default)."""
        return ParticlePreference(
            self._x, log_weights, self._h, normalize=normalize, validate=False
        )

    def _moment_sample(self) -> tuple[Tensor, Tensor]:
        # Mardia's measures of the weighted point set (not of the kernel-smoothed surrogate).
        return self._x, self._lw

    def to(self, dtype=None, device=None) -> ParticlePreference:
        return ParticlePreference(
            self._x.to(dtype=dtype, device=device),
            self._lw.to(dtype=dtype, device=device),
            self._h.to(dtype=dtype, device=device),
            validate=False,
        )

    def detach(self) -> ParticlePreference:
        return ParticlePreference(
            self._x.detach(), self._lw.detach(), self._h.detach(), validate=False
        )


class GaussianMixturePreference(Preference):
    """Gaussian mixture per step, ``P^t = sum_k pi_k^t N(means[t, k], covs[t, k])``.

    Parameters
    ----------
    means : Tensor (T, K, d)
    covs : Tensor (T, K, d, d), symmetric positive definite
    log_weights : Tensor (T, K) or (K,), optional (uniform by default); normalised here.
    """

    def __init__(
        self,
        means: Tensor,
        covs: Tensor,
        log_weights: Tensor | None = None,
        *,
        validate: bool = True,
    ) -> None:
        m = as_float_tensor("means", means)
        c = as_float_tensor("covs", covs, dtype=m.dtype, device=m.device)
        if validate:
            check_shape("means", m, (None, None, None), "(T, K, d)")
            check_finite("means", m)
            check_shape("covs", c, (*m.shape, m.shape[-1]), "(T, K, d, d)")
            check_spd("covs", c)
        T, K, _ = m.shape
        if log_weights is None:
            lw = torch.full((T, K), -math.log(K), dtype=m.dtype, device=m.device)
        else:
            lw = as_float_tensor("log_weights", log_weights, dtype=m.dtype, device=m.device)
            if lw.shape == (K,):
                lw = lw.expand(T, K)
            if validate:
                check_shape("log_weights", lw, (T, K), "(T, K) or (K,)")
                check_finite("log_weights", lw, allow_neg_inf=True)
            lw = lw - torch.logsumexp(lw, -1, keepdim=True)
        self._m, self._c, self._lw = m, c, lw

    @classmethod
    def from_gaussians(
        cls, gaussians: list[GaussianPreference], weights: list[float] | Tensor | None = None
    ) -> GaussianMixturePreference:
        """Mixture of whole Gaussian preferences (one mode each), weights ``(K,)``."""
        if not gaussians:
            raise ValueError("gaussians must hold at least one GaussianPreference")
        means = torch.stack([g.mean() for g in gaussians], 1)
        covs = torch.stack([g.covariance() for g in gaussians], 1)
        lw = None
        if weights is not None:
            w = as_float_tensor("weights", weights, dtype=means.dtype, device=means.device)
            check_shape("weights", w, (len(gaussians),), "(K,)")
            check_positive("weights", w)
            lw = torch.log(w)
        return cls(means, covs, lw)

    def components(self) -> Components:
        return Components(self._m, self._lw, self._c, "full")

    @property
    def T(self) -> int:
        return self._m.shape[0]

    @property
    def d(self) -> int:
        return self._m.shape[2]

    @property
    def K(self) -> int:
        return self._m.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self._m.dtype

    @property
    def device(self) -> torch.device:
        return self._m.device

    def to(self, dtype=None, device=None) -> GaussianMixturePreference:
        return GaussianMixturePreference(
            self._m.to(dtype=dtype, device=device),
            self._c.to(dtype=dtype, device=device),
            self._lw.to(dtype=dtype, device=device),
            validate=False,
        )

    def detach(self) -> GaussianMixturePreference:
        return GaussianMixturePreference(
            self._m.detach(), self._c.detach(), self._lw.detach(), validate=False
        )

    def moment_matched(self) -> GaussianPreference:
        """The Gaussian with the same per-step mean and covariance (what ``dsc-gaussian``
        must use for a multimodal prior)."""
        return GaussianPreference(self.mean(), self.covariance())


def straight_line_intent(
    start: Tensor,
    goal: Tensor,
    speed: float,
    dt: float,
    T: int,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Straight-line intent at the preferred speed, stopping at the goal, ``(T, d)``.

    ``x[t] = start + min(speed (t + 1) dt, |goal - start|) (goal - start) / |goal - start|``.
    """
    s = as_float_tensor("start", start, dtype=dtype, device=device)
    g = as_float_tensor("goal", goal, dtype=s.dtype, device=s.device)
    if s.dim() != 1:
        raise ValueError(f"start must have shape (d,), got {tuple(s.shape)}")
    check_shape("goal", g, (s.shape[0],), "(d,)")
    check_finite("start", s)
    check_finite("goal", g)
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    if int(T) < 1:
        raise ValueError(f"T must be a positive integer, got {T}")
    delta = g - s
    dist = torch.linalg.norm(delta)
    u = delta / dist if float(dist) > 0 else torch.zeros_like(delta)
    t = torch.arange(1, int(T) + 1, dtype=s.dtype, device=s.device) * dt
    travelled = torch.clamp(speed * t, max=float(dist))
    return s + travelled[:, None] * u


def gaussian_process_noise(
    T: int,
    n: int,
    d: int,
    dt: float,
    lengthscale: float | None,
    kernel: str = "se",
    generator: torch.Generator | None = None,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """Standard normal noise ``(T, n, d)``, correlated in time by a temporal kernel.

    Each of the ``n d`` sequences is ``z = L e``, ``L L^T = k(t_i, t_j)`` the temporal kernel's
    correlation matrix on ``t = dt, 2dt, ..., T dt`` (unit variance, with ``1e-8`` jitter);
    ``lengthscale=None`` gives independent steps.
    """
    dtype = dtype or torch.get_default_dtype()
    e = torch.randn(T, n, d, generator=generator, dtype=torch.float64)
    if lengthscale is None:
        return e.to(dtype)
    if kernel not in kernels.TEMPORAL_KERNELS:
        raise ValueError(
            f"kernel must be one of {sorted(kernels.TEMPORAL_KERNELS)}, got {kernel!r}"
        )
    t = torch.arange(1, T + 1, dtype=torch.float64) * dt
    k = kernels.TEMPORAL_KERNELS[kernel](t, t, lengthscale=lengthscale)
    L = torch.linalg.cholesky(k + 1e-8 * torch.eye(T, dtype=torch.float64))
    z = torch.einsum("ts,snd->tnd", L, e)
    return z.to(dtype)


def flexibility(p: Preference) -> Tensor:
    """Flexibility ``tr Cov(P^t)`` per step, ``(T,)`` (paper, Definition 3)."""
    return p.flexibility()
