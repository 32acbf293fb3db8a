"""Preferences: per-step distributions over positions, for one agent.

Three representations, all of which are Gaussian mixtures at every step (that is what makes
every overlap a closed form, :mod:`~ergodic_dso.distributions.components`):

* :class:`GaussianPreference`: ``P^t = N(mu^t, Sigma^t)``; intent = the means, flexibility =
  ``tr Sigma^t`` (paper, Definitions 1 to 3).
* :class:`ParticlePreference`: a weighted particle set ``{(x_n^t, w_n^t)}`` per step with the
  kernel density surrogate ``p^t(x) = sum_n w_n^t N(x; x_n^t, h_t^2 I)``. Particle ``n`` at
  successive steps is one trajectory sample. Weights are stored as log-weights.
  :class:`TrajectorySampler` draws them from a Gaussian or mixture prior with a fixed seed at
  every call (a planner's re-draws), keeping a Gaussian prior's draws.
* :class:`GaussianMixturePreference`: ``P^t = sum_k pi_k^t N(m_k^t, C_k^t)``, the multimodal
  prior ("left or right of the pillar").

:class:`Preference` is their common interface (:mod:`~ergodic_dso.distributions.base`);
:mod:`~ergodic_dso.distributions.priors` builds intents and correlated noise for priors.
Shapes: ``T`` steps, ``d`` dimensions (any ``d >= 1``), ``N`` particles, ``K`` components.
"""

from ergodic_dso.distributions.base import Preference, flexibility
from ergodic_dso.distributions.components import Components, log_cross_kernel
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.mixture import GaussianMixturePreference
from ergodic_dso.distributions.particles import (
    PRIOR_BANDWIDTH_FRACTION,
    ParticlePreference,
    TrajectorySampler,
)
from ergodic_dso.distributions.priors import gaussian_process_noise, straight_line_intent

__all__ = [
    "PRIOR_BANDWIDTH_FRACTION",
    "Components",
    "GaussianMixturePreference",
    "GaussianPreference",
    "ParticlePreference",
    "Preference",
    "TrajectorySampler",
    "flexibility",
    "gaussian_process_noise",
    "log_cross_kernel",
    "straight_line_intent",
]
