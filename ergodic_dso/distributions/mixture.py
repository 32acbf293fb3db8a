"""The Gaussian-mixture preference ``P^t = sum_k pi_k^t N(m_k^t, C_k^t)``, the multimodal
prior ("left or right of the pillar").

Shapes: ``T`` steps, ``K`` components, ``d`` dimensions.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ergodic_dso._validation import (
    ArgumentTypeError,
    as_float_tensor,
    check_coordinates,
    check_device,
    check_dtype,
    check_finite,
    check_log_weights,
    check_nonempty,
    check_shape,
    check_spd,
    check_weights,
)
from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.components import Components
from ergodic_dso.distributions.gaussian import GaussianPreference

__all__ = ["GaussianMixturePreference"]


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
            check_nonempty("means", m, "(T, K, d)")
            check_finite("means", m)
            check_coordinates("means", m)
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
                check_log_weights("log_weights", lw, (T, K), "(T, K) or (K,)")
            lw = lw - torch.logsumexp(lw, -1, keepdim=True)
        self._m, self._c, self._lw = m, c, lw

    @classmethod
    def from_gaussians(
        cls, gaussians: list[GaussianPreference], weights: list[float] | Tensor | None = None
    ) -> GaussianMixturePreference:
        """Mixture of whole Gaussian preferences (one mode each), weights ``(K,)``: finite,
        non-negative, not all zero (normalised here; uniform by default)."""
        if isinstance(gaussians, GaussianPreference) or not isinstance(
            gaussians, (list, tuple)
        ):
            raise ArgumentTypeError(
                "gaussians must be a list of GaussianPreference, got "
                f"{type(gaussians).__name__}"
            )
        if not gaussians:
            raise ValueError("gaussians must hold at least one GaussianPreference, got none")
        for k, g in enumerate(gaussians):
            if not isinstance(g, GaussianPreference):
                raise ArgumentTypeError(
                    f"gaussians[{k}] must be a GaussianPreference, got {type(g).__name__}"
                )
        spaces = {(g.T, g.d, g.dtype) for g in gaussians}
        if len(spaces) > 1:
            raise ValueError(
                f"gaussians must share (T, d, dtype), got {sorted(spaces, key=str)}"
            )
        means = torch.stack([g.mean() for g in gaussians], 1)
        covs = torch.stack([g.covariance() for g in gaussians], 1)
        lw = None
        if weights is not None:
            w = as_float_tensor("weights", weights, dtype=means.dtype, device=means.device)
            check_weights("weights", w, (len(gaussians),), "(K,)")
            lw = torch.log(w)  # a zero weight is log-weight -inf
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
        dtype, device = check_dtype("dtype", dtype), check_device("device", device)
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
