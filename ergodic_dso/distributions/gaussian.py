"""The Gaussian preference ``P^t = N(mu^t, Sigma^t)``: intent = the means, flexibility =
``tr Sigma^t`` (paper, Definitions 1 to 3).

Shapes: ``T`` steps, ``d`` dimensions.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ergodic_dso._validation import (
    as_float_tensor,
    check_coordinates,
    check_device,
    check_dtype,
    check_finite,
    check_nonempty,
    check_real,
    check_shape,
    check_spd,
)
from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.components import Components
from ergodic_dso.distributions.priors import straight_line_intent

__all__ = ["GaussianPreference"]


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
            check_nonempty("mean", mean, "(T, d)")
            T, d = mean.shape
            check_shape("cov", cov, (T, d, d), "(T, d, d)")
            check_finite("mean", mean)
            check_coordinates("mean", mean)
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
        check_real("std", std, low=0.0, low_open=True)
        check_real("diffusion", diffusion, low=0.0)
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
        dtype, device = check_dtype("dtype", dtype), check_device("device", device)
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
