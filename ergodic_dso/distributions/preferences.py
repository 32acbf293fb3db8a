"""Re-exports of the preference classes under ``ergodic_dso.distributions.preferences``.

This module exists for the old import paths only; the code lives in
:mod:`~ergodic_dso.distributions.components` (:class:`Components`, :func:`log_cross_kernel`),
:mod:`~ergodic_dso.distributions.base` (:class:`Preference`, :func:`flexibility`),
:mod:`~ergodic_dso.distributions.gaussian`, :mod:`~ergodic_dso.distributions.mixture`,
:mod:`~ergodic_dso.distributions.particles` and :mod:`~ergodic_dso.distributions.priors`.
"""

from ergodic_dso.distributions.base import Preference, flexibility
from ergodic_dso.distributions.components import Components
from ergodic_dso.distributions.components import log_cross_kernel as log_cross_kernel
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.mixture import GaussianMixturePreference
from ergodic_dso.distributions.particles import PRIOR_BANDWIDTH_FRACTION as PRIOR_BANDWIDTH_FRACTION
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.distributions.priors import gaussian_process_noise, straight_line_intent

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
