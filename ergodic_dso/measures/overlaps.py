"""Pairwise safety as inner products of distributions.

With a Dirac delta collision function (paper, Remark 1) the expected collision of two agents
at step ``t`` is

.. math:: E[S] = \\langle P_i^t, P_j^t \\rangle = \\int p_i(x) p_j(x) dx

in closed form for every pair of representations, since all are Gaussian mixtures:
``sum_{k,l} w_k v_l N(m_k - n_l; 0, C_k + D_l)``. An optional Gaussian collision kernel of
width ``rho`` adds ``rho^2 I`` to each covariance sum. The collision probability
``V_d(rho) <P_i, P_j>`` (``pi rho^2 <P_i, P_j>`` in 2-D) approximates the probability that the
agents' centres are closer than ``rho`` (the sum of the radii).
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch
from torch import Tensor

from ergodic_dso._validation import (
    ArgumentTypeError,
    check_int,
    check_real,
    check_same_space,
    describe,
)
from ergodic_dso.distributions.base import Preference, check_preference
from ergodic_dso.distributions.components import log_cross_kernel

__all__ = [
    "ball_volume",
    "log_overlap",
    "overlap",
    "overlap_to_probability",
    "probability_to_overlap",
]


def log_overlap(p: Preference, q: Preference, collision_width: float | None = None) -> Tensor:
    """``log <P^t, Q^t>`` per step, ``(T,)``, computed with ``logsumexp`` (see :func:`overlap`)."""
    check_preference("p", p)
    check_preference("q", q)
    check_same_space("p", p, "q", q)
    a, b = p.components(), q.components()
    extra = 0.0
    if collision_width is not None:
        rho = check_real("collision_width", collision_width, low=0.0, low_open=True)
        if not math.isfinite(rho * rho):
            raise ValueError(
                f"collision_width must be at most 1e154 (its square is a variance), got "
                f"{rho:g}"
            )
        extra = collision_width**2
    lk = log_cross_kernel(a, b, extra)
    return torch.logsumexp(
        (a.log_weights[:, :, None] + b.log_weights[:, None, :] + lk).flatten(1), -1
    )


def overlap(p: Preference, q: Preference, collision_width: float | None = None) -> Tensor:
    """Inner product of two preferences' densities per step, ``(T,)``, in density units.

    .. math:: \\langle P^t, Q^t \\rangle = \\sum_{k,l} w_k^t v_l^t
              N(m_k^t - n_l^t; 0, C_k^t + D_l^t + \\rho^2 I)

    Gaussian and Gaussian: ``N(mu_p - mu_q; 0, Sigma_p + Sigma_q)``; particles and particles:
    ``sum_{n,m} w_n v_m N(x_n - y_m; 0, (h_p^2 + h_q^2) I)``; Gaussian and particles:
    ``sum_m v_m N(mu - y_m; 0, Sigma + h^2 I)``; mixtures likewise.

    Parameters
    ----------
    p, q : Preference
        Same ``T``, ``d`` and dtype.
    collision_width : float, optional
        Width ``rho`` of a Gaussian collision kernel ``N(x_p - x_q; 0, rho^2 I)``; ``None``
        is the Dirac delta of the paper.

    Returns
    -------
    Tensor (T,)
    """
    return log_overlap(p, q, collision_width).exp()


def ball_volume(radius: float, d: int) -> float:
    """Volume of the ``d``-ball, ``pi^{d/2} r^d / Gamma(d/2 + 1)``.

    ``2 r`` in 1-D, ``pi r^2`` in 2-D.
    """
    r = check_real("radius", radius, low=0.0, low_open=True)
    check_int("d", d, 1)
    try:
        volume = math.pi ** (d / 2) * radius**d / math.gamma(d / 2 + 1)
    except OverflowError:
        volume = math.inf
    if not 0.0 < float(volume) < math.inf:
        raise ValueError(
            f"radius must give a ball volume a float can hold in d = {d}, got radius {r:g} "
            f"(volume {'0' if float(volume) == 0 else 'inf'})"
        )
    return volume


def _numeric(x: object) -> bool:
    """A real number, a tensor or a NumPy array of real numbers (not a bool)."""
    if isinstance(x, np.ndarray):
        return x.dtype.kind in "iuf"
    return isinstance(x, (numbers.Real, Tensor)) and not isinstance(x, bool)


def overlap_to_probability(
    overlap_value: Tensor | np.ndarray | float, radius: float, d: int = 2
):
    """Collision probability ``V_d(rho) <P, Q>`` from an overlap in density units (a number,
    a tensor or a NumPy array of any shape; the result has its type and shape)."""
    if not _numeric(overlap_value):
        raise ArgumentTypeError(
            "overlap_value must be a number, a tensor or a NumPy array of real numbers, got "
            f"{describe(overlap_value)}"
        )
    return overlap_value * ball_volume(radius, d)


def probability_to_overlap(
    probability: Tensor | np.ndarray | float, radius: float, d: int = 2
):
    """Overlap bound in density units for a collision probability ``p``: ``p / V_d(rho)``
    (a number, a tensor or a NumPy array; the result has its type and shape)."""
    if isinstance(probability, (int, float)):
        check_real("probability", probability, low=0.0, high=1.0, low_open=True, high_open=True)
    elif not _numeric(probability):
        raise ArgumentTypeError(
            "probability must be a number, a tensor or a NumPy array of real numbers, got "
            f"{describe(probability)}"
        )
    return probability / ball_volume(radius, d)
