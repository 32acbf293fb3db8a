"""Divergences of a preference to its prior, per time step, ``(T,)``.

* :func:`kl`: Kullback-Leibler ``KL(P || Q) = E_P[log p - log q]``; closed form for two
  Gaussians, a sample estimate otherwise.
* :func:`ergodic_metric`: the kernel ergodic metric, the squared L2 distance of the densities
  ``<p, p> - 2 <p, q> + <q, q>``, closed form for every representation.
* :func:`wasserstein2`: the squared 2-Wasserstein distance ``W_2^2``; Bures closed form for
  Gaussians, exact optimal transport (POT) between point sets otherwise.

``DIVERGENCES`` maps the names used by :class:`~ergodic_dso.CouplingProblem` to them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch
from torch import Tensor

import kernels
from ergodic_dso._validation import check_instance, check_int, check_same_space
from ergodic_dso.distributions.base import Preference, check_preference
from ergodic_dso.distributions.components import Components
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.measures._support import same_support
from ergodic_dso.measures.overlaps import overlap

__all__ = ["DIVERGENCES", "ergodic_metric", "kl", "kl_gaussian", "kl_weights", "wasserstein2"]

_SEED = 0


def kl_gaussian(p: GaussianPreference, q: GaussianPreference) -> Tensor:
    """Closed-form ``KL(N(m_p, S_p) || N(m_q, S_q))`` per step, ``(T,)``.

    .. math:: \\tfrac12 [\\mathrm{tr}(S_q^{-1} S_p) + (m_q - m_p)^\\top S_q^{-1} (m_q - m_p)
              - d + \\log|S_q| - \\log|S_p|]
    """
    Lq, Lp = q.cholesky, p.cholesky
    d = p.d
    A = torch.linalg.solve_triangular(Lq, Lp, upper=False)  # Lq^{-1} Lp
    trace = (A * A).sum((-2, -1))
    diff = (q.mean() - p.mean()).unsqueeze(-1)
    z = torch.linalg.solve_triangular(Lq, diff, upper=False).squeeze(-1)
    maha = (z * z).sum(-1)
    logdet_q = 2 * torch.log(torch.diagonal(Lq, dim1=-2, dim2=-1)).sum(-1)
    logdet_p = 2 * torch.log(torch.diagonal(Lp, dim1=-2, dim2=-1)).sum(-1)
    return 0.5 * (trace + maha - d + logdet_q - logdet_p)


def kl_weights(lw: Tensor, lv: Tensor) -> Tensor:
    """``sum_n w_n (log w_n - log v_n)`` over the last axis, ``(...,)``, for log-weights
    ``lw, lv (..., N)`` of the same particles (:func:`kl`'s ``"weights"`` form; ``w_n = 0``
    terms count 0). Each row is the same reduction however many rows are stacked."""
    w = lw.exp()
    # Mask the log-ratio, not the product: 0 * (-inf) in the unused branch of a where
    # would still send NaN into the gradient.
    ratio = torch.where(w > 0, lw - lv, torch.zeros_like(w))
    return (w * ratio).sum(-1)


def kl(
    p: Preference,
    q: Preference,
    method: Literal["auto", "closed", "weights", "plugin", "sample"] = "auto",
    n_samples: int = 512,
) -> Tensor:
    """Kullback-Leibler divergence ``KL(P^t || Q^t)`` per step, ``(T,)``.

    Methods (``"auto"`` picks the first that applies):

    * ``"closed"``: two Gaussians, :func:`kl_gaussian`;
    * ``"weights"``: two particle sets on the *same* particles (``P`` reweights ``Q``'s
      samples, the importance-weight form): ``sum_n w_n (log w_n - log v_n)``;
    * ``"plugin"``: ``P`` is a particle set that has moved: the KDE plug-in estimate
      ``sum_n w_n (log p(x_n) - log q(x_n))`` with ``p`` the kernel density surrogate;
    * ``"sample"``: ``P`` Gaussian or mixture, ``Q`` anything: Monte Carlo with
      ``n_samples`` reparameterised draws of a fixed seed,
      ``mean_s (log p(x_s) - log q(x_s))`` (deterministic and differentiable).

    Raises
    ------
    ValueError
        If the spaces differ or the requested method does not apply.
    """
    _check_pair(p, q)
    check_instance("method", method, str, "one of 'auto', 'closed', 'weights', 'plugin', "
                   "'sample'")
    check_int("n_samples", n_samples, 1)
    gauss = isinstance(p, GaussianPreference) and isinstance(q, GaussianPreference)
    parts = isinstance(p, ParticlePreference)
    same = None  # whether p reweights q's particles (checked once)
    if method == "auto":
        if gauss:
            method = "closed"
        elif parts and isinstance(q, ParticlePreference) and (same := same_support(p, q)):
            method = "weights"
        elif parts:
            method = "plugin"
        else:
            method = "sample"
    if method == "closed":
        if not gauss:
            raise ValueError("kl method 'closed' needs two GaussianPreference arguments")
        return kl_gaussian(p, q)  # type: ignore[arg-type]
    if method == "weights":
        if same is None:
            same = parts and isinstance(q, ParticlePreference) and same_support(p, q)
        if not same:
            raise ValueError(
                "kl method 'weights' needs two ParticlePreference on the same particles"
            )
        return kl_weights(p.log_weights, q.log_weights)
    if method == "plugin":
        if not parts:
            raise ValueError("kl method 'plugin' needs p to be a ParticlePreference")
        x = p.particles
        return (p.weights * (p.log_prob(x) - q.log_prob(x))).sum(-1)
    if method == "sample":
        if parts:
            raise ValueError("kl method 'sample' needs p to be Gaussian or a mixture; use 'plugin'")
        g = torch.Generator().manual_seed(_SEED)
        x = p.sample(n_samples, generator=g)
        return (p.log_prob(x) - q.log_prob(x)).mean(-1)
    raise ValueError(
        f"method must be one of 'auto', 'closed', 'weights', 'plugin', 'sample'; got {method!r}"
    )


def ergodic_metric(p: Preference, q: Preference) -> Tensor:
    """Kernel ergodic metric: squared L2 distance of the densities per step, ``(T,)``.

    .. math:: \\| p - q \\|^2 = \\langle p, p \\rangle - 2 \\langle p, q \\rangle
              + \\langle q, q \\rangle

    Closed form through :func:`~ergodic_dso.overlap` for every pair of representations.
    Where the three terms cancel to within their rounding error (``p`` close to ``q``, or
    narrow kernels far from the origin) the steps concerned are computed again as the
    quadratic form ``c^T G c`` of the signed mixture ``p - q`` (:func:`_squared_distance`),
    which cannot come out negative; the result is ``>= 0`` at every step.
    """
    _check_pair(p, q)
    pp, pq, qq = overlap(p, p), overlap(p, q), overlap(q, q)
    naive = pp - 2.0 * pq + qq
    bad = naive <= _cancellation_bound(p, q) * (pp + qq)
    if not bool(bad.any()):
        return naive
    return torch.where(bad, _squared_distance(p, q), naive)


def _check_pair(p: object, q: object) -> None:
    check_preference("p", p)
    check_preference("q", q)
    check_same_space("p", p, "q", q)


def _cancellation_bound(p: Preference, q: Preference) -> Tensor:
    """Per step, ``(T,)``: a bound on the relative rounding error of the overlaps,
    ``64 eps (1 + R^2 / v)`` with ``R`` the largest distance of a component mean from the
    pair's centre and ``v`` the least summed variance of two components (the overlaps expand
    ``|m - n|^2`` about that centre, whose error is ``eps R^2`` in units of ``v``). Below
    this fraction of ``<p, p> + <q, q>`` the form ``<p, p> - 2 <p, q> + <q, q>`` has no
    correct digit left."""
    a, b = p.components(), q.components()
    with torch.no_grad():
        centre = 0.5 * (a.means.mean(1, keepdim=True) + b.means.mean(1, keepdim=True))
        r2 = torch.cat([a.means, b.means], 1).sub(centre).square().sum(-1).amax(-1)
        var = [_least_variance(c) for c in (a, b)]
        v = 2.0 * torch.minimum(var[0], var[1])
        return 64.0 * torch.finfo(p.dtype).eps * (1.0 + r2 / v)


def _least_variance(c: Components) -> Tensor:
    """The least variance along any axis of any component, per step, ``(T,)``."""
    if c.kind == "iso":
        return c.cov.amin(-1)
    return torch.linalg.eigvalsh(c.full_cov()).amin((-2, -1))


def _squared_distance(p: Preference, q: Preference) -> Tensor:
    """``||p - q||^2`` per step, ``(T,)``, as the quadratic form ``c^T G c`` of the signed
    mixture ``p - q = sum_k c_k N(m_k, C_k)`` with ``G_kl = N(m_k - m_l; 0, C_k + C_l)``.

    ``G`` is the Gram matrix of the components in ``L^2``, positive semi-definite, so the
    exact value is ``>= 0``: the clamp at zero removes rounding error only. The differences
    ``m_k - m_l`` are taken directly (no expansion about a centre) and the sum is formed in
    float64; two particle sets on the same particles and bandwidth enter as one set with
    ``c = w_p - w_q`` (the weights cancel before the kernel is applied).
    """
    a, b = p.components(), q.components()
    same = (
        isinstance(p, ParticlePreference)
        and isinstance(q, ParticlePreference)
        and same_support(p, q)
        and bool(torch.equal(p.bandwidth, q.bandwidth))
    )
    wide = torch.float64 if p.dtype in (torch.float16, torch.bfloat16, torch.float32) else p.dtype
    T, d = p.T, p.d
    if same:
        means, c = a.means, a.log_weights.exp() - b.log_weights.exp()
        kind, cov = "iso", a.cov.expand(T, a.means.shape[1])
    else:
        means = torch.cat([a.means, b.means], 1)
        c = torch.cat([a.log_weights.exp(), -b.log_weights.exp()], 1)
        if a.kind == "iso" and b.kind == "iso":
            kind = "iso"
            cov = torch.cat([a.cov.expand(T, a.means.shape[1]),
                             b.cov.expand(T, b.means.shape[1])], 1)
        else:
            kind = "full"
            fa, fb = a.full_cov(), b.full_cov()
            cov = torch.cat([fa.expand(T, a.means.shape[1], d, d),
                             fb.expand(T, b.means.shape[1], d, d)], 1)
    means, c, cov = means.to(wide), c.to(wide), cov.to(wide)
    out = []
    for t in range(T):  # one (n, n) Gram matrix at a time
        diff = means[t, :, None, :] - means[t, None, :, :]  # (n, n, d)
        if kind == "iso":
            var = cov[t, :, None] + cov[t, None, :]
            log_g = kernels.log_normal_pdf(diff, var, kind="iso")
        else:
            log_g = kernels.log_normal_pdf(diff, cov[t, :, None] + cov[t, None, :], kind="full")
        out.append(c[t] @ log_g.exp() @ c[t])
    return torch.stack(out).clamp_min(0.0).to(p.dtype)


def _points(p: Preference, n_samples: int) -> tuple[Tensor, Tensor]:
    if isinstance(p, ParticlePreference):
        return p.particles, p.weights
    g = torch.Generator().manual_seed(_SEED)
    x = p.sample(n_samples, generator=g)
    return x, torch.full(x.shape[:-1], 1.0 / n_samples, dtype=x.dtype, device=x.device)


def _bures_trace(Sp: Tensor, Lq: Tensor) -> Tensor:
    # tr (Sq^{1/2} Sp Sq^{1/2})^{1/2} = sum sqrt(eig(Lq^T Sp Lq)), a similar matrix; only the
    # eigenvalues are differentiated, which stays finite for repeated eigenvalues.
    M = Lq.transpose(-1, -2) @ Sp @ Lq
    M = 0.5 * (M + M.transpose(-1, -2))
    return torch.linalg.eigvalsh(M).clamp_min(0.0).sqrt().sum(-1)


def wasserstein2(p: Preference, q: Preference, n_samples: int = 256) -> Tensor:
    """Squared 2-Wasserstein distance ``W_2^2(P^t, Q^t)`` per step, ``(T,)``.

    * Two Gaussians (Bures):
      ``|m_p - m_q|^2 + tr S_p + tr S_q - 2 tr (S_q^{1/2} S_p S_q^{1/2})^{1/2}``.
    * Otherwise exact optimal transport (``ot.emd2``) between the weighted point sets, with
      squared Euclidean cost; Gaussians and mixtures enter as ``n_samples`` fixed-seed
      draws. For particles this is the distance between the point sets, an upper bound on
      that between their kernel surrogates when both use the same bandwidth.
      Differentiable in the weights and positions.
    """
    _check_pair(p, q)
    check_int("n_samples", n_samples, 1)
    if isinstance(p, GaussianPreference) and isinstance(q, GaussianPreference):
        mean_term = ((p.mean() - q.mean()) ** 2).sum(-1)
        tr = torch.diagonal(p.covariance() + q.covariance(), dim1=-2, dim2=-1).sum(-1)
        return (mean_term + tr - 2.0 * _bures_trace(p.covariance(), q.cholesky)).clamp_min(0.0)
    import ot  # POT, imported lazily: it is slow to import

    xp, wp = _points(p, n_samples)
    xq, wq = _points(q, n_samples)
    out = []
    for t in range(p.T):
        M = torch.cdist(xp[t], xq[t]) ** 2
        a = wp[t] / wp[t].sum()
        b = wq[t] / wq[t].sum()
        # POT's default cap of 1e5 network-simplex iterations stops short of the optimum (with
        # only a warning) from a few thousand points on; the cap only bounds the work.
        n_iter = max(100_000, 10 * M.shape[0] * M.shape[1])
        out.append(ot.emd2(a, b, M, numItermax=n_iter))
    return torch.stack(out)


DIVERGENCES: dict[str, Callable[[Preference, Preference], Tensor]] = {
    "kl": kl,
    "ergodic": ergodic_metric,
    "wasserstein": wasserstein2,
}
