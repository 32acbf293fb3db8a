"""The particle preference: a weighted particle set ``{(x_n^t, w_n^t)}`` per step with the
kernel density surrogate ``p^t(x) = sum_n w_n^t N(x; x_n^t, h_t^2 I)``.

Particle ``n`` at successive steps is one trajectory sample; weights are stored as
log-weights. Shapes: ``T`` steps, ``N`` particles, ``d`` dimensions.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

import kernels
from ergodic_dso._validation import (
    as_float_tensor,
    check_coordinates,
    check_device,
    check_dtype,
    check_finite,
    check_instance,
    check_int,
    check_log_weights,
    check_nonempty,
    check_positive,
    check_shape,
    check_variances,
)
from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.components import Components
from ergodic_dso.distributions.priors import gaussian_process_noise

__all__ = [
    "PRIOR_BANDWIDTH_FRACTION",
    "ParticlePreference",
    "TrajectoryDraws",
    "TrajectorySampler",
]

# Default bandwidth of particle sets made from a prior, as a fraction of the prior's spread
# sqrt(tr Cov / d). Scott's rule over-smooths and inflates every overlap, which limits how
# well a preference can make room: 22 % above the exact optimum with Scott's bandwidth versus
# 2 % at a tenth of the spread, on a 1-D reference problem.
PRIOR_BANDWIDTH_FRACTION = 0.1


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
            check_nonempty("particles", x, "(T, N, d)")
            check_finite("particles", x)
            check_coordinates("particles", x)
        T, N, _ = x.shape
        if log_weights is None:
            lw = torch.full((T, N), -math.log(N), dtype=x.dtype, device=x.device)
        else:
            lw = _checked_log_weights(log_weights, x, normalize, validate)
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
            h = h.clamp_min(torch.finfo(self._x.dtype).eps ** 0.5)
            if validate and not bool(torch.isfinite(h).all()):
                spread = float(self._x.detach().abs().max())
                raise ValueError(
                    f"bandwidth must be finite; the rule {bandwidth!r} got "
                    f"{float(h.max()):g} (the particles' spread overflows {self._x.dtype}: "
                    f"max |particles| = {spread:.3g}); rescale the coordinates or pass a "
                    "bandwidth"
                )
            if validate:
                check_variances("bandwidth", h * h, "squares")
            return h
        h = as_float_tensor("bandwidth", bandwidth, dtype=self._x.dtype, device=self._x.device)
        if h.dim() == 0:
            h = h.expand(T)
        if validate:
            check_shape("bandwidth", h, (T,), "(T,)")
            check_positive("bandwidth", h)
            check_variances("bandwidth", h * h, "squares")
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
        anchored: bool = False,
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
        anchored : bool
            Trajectories that start where the prior's intent starts: the noise is
            conditioned on ``z(0) = 0`` at the present, one step before the first
            (:func:`~ergodic_dso.distributions.priors.gaussian_process_noise`), so step
            ``t``'s spread is the prior's times ``sqrt(1 - k((t + 1) dt, 0)^2)``, small at
            the first steps and the prior's after a few length scales. The samples of
            plans that are motions: each is a smooth motion from the agent's position
            rather than a jump to an independent draw of the first step.
        """
        c = _check_prior(prior, n)
        draws = _draws(prior, c, n, generator, lengthscale, dt, kernel, anchored)
        return cls._from_draws(prior, c, draws, bandwidth)

    @classmethod
    def _trusted(cls, x: Tensor, lw: Tensor, h: Tensor) -> ParticlePreference:
        """A particle set of tensors its caller guarantees: particles ``x (T, N, d)``,
        normalised log-weights ``lw (T, N)`` and bandwidths ``h (T,)`` of one floating dtype
        and device (what ``ParticlePreference(x, lw, h, validate=False)`` keeps of them,
        without the conversions that leave them as they are): a solver's result on its
        problem's particles."""
        p = cls.__new__(cls)
        p._x, p._lw, p._h = x, lw, h
        return p

    @classmethod
    def _from_draws(
        cls, prior: Preference, c: Components, draws: TrajectoryDraws, bandwidth
    ) -> ParticlePreference:
        """The trajectory samples ``x_n^t = m_k^t + L_k^t z_n^t`` of :meth:`from_preference`
        for the prior's components ``c`` and the random ``draws``."""
        T, K, d = c.means.shape
        full = c.full_cov().expand(T, K, d, d)
        chol = torch.linalg.cholesky(full)
        m = c.means[:, draws.comp]  # (T, n, d)
        L = chol[:, draws.comp]  # (T, n, d, d)
        x = m + (L @ draws.z.unsqueeze(-1)).squeeze(-1)
        if not (isinstance(bandwidth, str) and bandwidth == "prior"):
            return cls(x, draws.lw, bandwidth, normalize=draws.lw is not None)
        # the prior's own moments: the samples have its shape and are finite, and the
        # bandwidth is positive; what is left to check is their range
        h = PRIOR_BANDWIDTH_FRACTION * torch.sqrt(prior.flexibility() / d)
        check_coordinates("particles", x)
        check_variances("bandwidth", h * h, "squares")
        return cls(x, draws.lw, h, normalize=draws.lw is not None, validate=False)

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
        """Same particles and bandwidth, new log-weights ``(T, N)`` (normalised by default).

        The log-weights are checked as the constructor checks them: shape ``(T, N)``, finite
        or ``-inf`` (NaN and ``+inf`` refused), at least one finite entry per step, and, with
        ``normalize=False``, ``logsumexp = 0`` per step.
        """
        lw = _checked_log_weights(log_weights, self._x, normalize, True)
        return ParticlePreference(self._x, lw, self._h, validate=False)

    def _moment_sample(self) -> tuple[Tensor, Tensor]:
        # Mardia's measures of the weighted point set (not of the kernel-smoothed surrogate).
        return self._x, self._lw

    def to(self, dtype=None, device=None) -> ParticlePreference:
        dtype, device = check_dtype("dtype", dtype), check_device("device", device)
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


class TrajectoryDraws(NamedTuple):
    """The random part of :meth:`ParticlePreference.from_preference`'s samples of a prior
    with ``K`` components, ``T`` steps, ``d`` dimensions and ``n`` trajectories."""

    comp: Tensor  # (n,) the component each trajectory follows
    lw: Tensor | None  # (T, n) importance log-weights; None: uniform (constant mixture weights)
    z: Tensor  # (T, n, d) standard normal noise correlated in time, the prior's dtype


def _check_prior(prior: object, n: object) -> Components:
    """The components of a Gaussian or Gaussian-mixture ``prior`` to sample ``n``
    trajectories of (the errors of :meth:`ParticlePreference.from_preference`)."""
    check_instance("prior", prior, Preference, "a GaussianPreference or a "
                   "GaussianMixturePreference")  # fmt: skip
    if isinstance(prior, ParticlePreference):
        raise ValueError("prior must be Gaussian or a Gaussian mixture to sample trajectories")
    check_int("n", n, 1)
    return prior.components()


def _draws(
    prior: Preference, c: Components, n: int, generator: torch.Generator | None,
    lengthscale: float | None, dt: float, kernel: str, anchored: bool,
) -> TrajectoryDraws:  # fmt: skip
    """The draws of :meth:`ParticlePreference.from_preference` from ``generator`` for the
    prior's components ``c``, in its order: a component per trajectory by the time-averaged
    mixture weights ``pi_bar_k`` (and the importance log-weights ``log pi_k^t - log
    pi_bar_k`` where the weights change over time), then the temporally correlated noise
    (:func:`~ergodic_dso.distributions.priors.gaussian_process_noise`)."""
    T, K, d = c.means.shape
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
    z = gaussian_process_noise(
        T, n, d, dt, lengthscale, kernel, generator, prior.dtype, anchored=anchored
    )
    return TrajectoryDraws(comp, lw, z.to(prior.device))


class TrajectorySampler:
    """Trajectory samples of Gaussian and Gaussian-mixture priors from a fixed seed, as a
    planner re-draws them at every call so that particle ``n`` keeps its noise draw.

    ``sampler.sample(prior)`` is ``ParticlePreference.from_preference(prior, n,
    torch.Generator().manual_seed(seed), bandwidth, lengthscale, dt, kernel, anchored)``,
    the same particles to the bit. The draws of a prior with one component (a Gaussian)
    do not depend on the prior: every trajectory follows that component with a uniform
    weight, and the noise comes from the seed alone. They are drawn once per ``(T, d,
    dtype, device)`` and kept, which saves a re-planning call the noise's draw and
    temporal Cholesky factor per agent; mixtures are drawn at every call.

    Parameters
    ----------
    n : int, trajectories per prior
    seed : int, the generator's seed at every call
    lengthscale, dt, kernel, anchored : as in :meth:`ParticlePreference.from_preference`
    """

    def __init__(
        self,
        n: int,
        seed: int,
        *,
        lengthscale: float | None = 1.0,
        dt: float = 0.2,
        kernel: str = "se",
        anchored: bool = False,
    ) -> None:
        check_int("n", n, 1)
        check_int("seed", seed)
        self.n, self.seed = int(n), int(seed)
        self.lengthscale, self.dt, self.kernel, self.anchored = lengthscale, dt, kernel, anchored
        self._kept: dict[tuple, TrajectoryDraws] = {}

    def draws(self, prior: Preference) -> TrajectoryDraws:
        """The draws of :meth:`sample` for ``prior`` (those of a one-component prior kept)."""
        return self._draws(prior, _check_prior(prior, self.n))

    def _draws(self, prior: Preference, c: Components) -> TrajectoryDraws:
        T, K, d = c.means.shape
        key = (T, d, prior.dtype, str(prior.device))
        if K == 1 and key in self._kept:
            return self._kept[key]
        out = _draws(prior, c, self.n, torch.Generator().manual_seed(self.seed),
                     self.lengthscale, self.dt, self.kernel, self.anchored)  # fmt: skip
        if K == 1:
            self._kept[key] = out
        return out

    def sample(self, prior: Preference, bandwidth: float | Tensor | str | None = "prior"
               ) -> ParticlePreference:  # fmt: skip
        """``n`` trajectory samples of ``prior`` (see the class)."""
        c = _check_prior(prior, self.n)
        return ParticlePreference._from_draws(prior, c, self._draws(prior, c), bandwidth)


def _checked_log_weights(log_weights: object, x: Tensor, normalize: bool, validate: bool) -> Tensor:
    """Log-weights ``(T, N)`` for the particles ``x (T, N, d)``: converted, checked (with
    ``validate``: :func:`~ergodic_dso._validation.check_log_weights`, and normalisation
    unless ``normalize``) and normalised when asked."""
    T, N = x.shape[0], x.shape[1]
    lw = as_float_tensor("log_weights", log_weights, dtype=x.dtype, device=x.device)
    if validate:
        check_log_weights("log_weights", lw, (T, N), "(T, N)")
    if normalize:
        return lw - torch.logsumexp(lw, -1, keepdim=True)
    if validate:
        tot = torch.logsumexp(lw, -1)
        tol = 1e-4 if x.dtype in (torch.float32, torch.float16, torch.bfloat16) else 1e-8
        if bool((tot.abs() > tol).any()):
            raise ValueError(
                "log_weights must normalise (weights sum to 1 per step); the worst step sums "
                f"to {float(tot.abs().max().exp()):.6g}, got normalize=False. Pass "
                "normalize=True to normalise them."
            )
    return lw
