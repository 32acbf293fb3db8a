"""Building blocks of priors: the straight-line intent and temporally correlated noise.

* :func:`straight_line_intent`: ``x[t] = start + min(speed (t + 1) dt, |goal - start|) u``.
* :func:`gaussian_process_noise`: standard normal sequences correlated in time by a temporal
  kernel (:data:`kernels.TEMPORAL_KERNELS`), for trajectory samples.
"""

from __future__ import annotations

import torch
from torch import Tensor

import kernels
from ergodic_dso._validation import (
    as_float_tensor,
    check_dtype,
    check_finite,
    check_int,
    check_nonempty,
    check_real,
    check_shape,
)

__all__ = ["gaussian_process_noise", "straight_line_intent"]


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
    check_nonempty("start", s, "(d,)")
    check_shape("goal", g, (s.shape[0],), "(d,)")
    check_finite("start", s)
    check_finite("goal", g)
    check_real("speed", speed, low=0.0, low_open=True)
    check_real("dt", dt, low=0.0, low_open=True)
    check_int("T", T, 1)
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
    anchored: bool = False,
) -> Tensor:
    """Standard normal noise ``(T, n, d)``, correlated in time by a temporal kernel.

    Each of the ``n d`` sequences is ``z = L e``, ``L L^T = k(t_i, t_j)`` the temporal kernel's
    correlation matrix on ``t = dt, 2dt, ..., T dt`` (unit variance, with ``1e-8`` jitter);
    ``lengthscale=None`` gives independent steps.

    ``anchored=True`` conditions each sequence on ``z(0) = 0`` (the present, one step before
    the first): the covariance is ``k(t_i, t_j) - k(t_i, 0) k(0, t_j)``, so the variance
    ``1 - k(t, 0)^2`` grows from near 0 at the first step to about 1 after a few length
    scales. Trajectories built on it start where the agent stands and move smoothly from
    there (the samples of plans that are motions). Needs a ``lengthscale``.
    """
    check_int("T", T, 1)
    check_int("n", n, 1)
    check_int("d", d, 1)
    if lengthscale is not None:
        check_real("lengthscale", lengthscale, low=0.0, low_open=True)
        check_real("dt", dt, low=0.0, low_open=True)
    dtype = check_dtype("dtype", dtype) or torch.get_default_dtype()
    e = torch.randn(T, n, d, generator=generator, dtype=torch.float64)
    if lengthscale is None:
        if anchored:
            raise ValueError("anchored noise needs a lengthscale (got lengthscale=None)")
        return e.to(dtype)
    if kernel not in kernels.TEMPORAL_KERNELS:
        raise ValueError(
            f"kernel must be one of {sorted(kernels.TEMPORAL_KERNELS)}, got {kernel!r}"
        )
    t = torch.arange(1, T + 1, dtype=torch.float64) * dt
    k = kernels.TEMPORAL_KERNELS[kernel](t, t, lengthscale=lengthscale)
    if anchored:
        k0 = kernels.TEMPORAL_KERNELS[kernel](t, t.new_zeros(1), lengthscale=lengthscale)
        k = k - k0 @ k0.T
    L = torch.linalg.cholesky(k + 1e-8 * torch.eye(T, dtype=torch.float64))
    z = torch.einsum("ts,snd->tnd", L, e)
    return z.to(dtype)
