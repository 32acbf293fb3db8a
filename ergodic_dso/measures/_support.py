"""Whether two particle preferences share their particles (then one reweights the other).

:func:`~ergodic_dso.measures.divergences.kl` takes its importance-weight form
``sum_n w_n (log w_n - log v_n)`` exactly when :func:`same_support` holds; the batched solver
asks the same question to pick the same form.
"""

from __future__ import annotations

import torch

from ergodic_dso.distributions.particles import ParticlePreference

__all__ = ["same_support"]


def same_support(p: ParticlePreference, q: ParticlePreference) -> bool:
    """``True`` if ``p`` and ``q`` hold the same particles ``(T, N, d)`` (the same tensor or
    equal values)."""
    return p.particles is q.particles or (
        p.particles.shape == q.particles.shape and bool(torch.equal(p.particles, q.particles))
    )
