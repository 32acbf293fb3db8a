"""Which problems the dual solver takes (:mod:`ergodic_dso.solvers.dual`)."""

from __future__ import annotations

import math

import torch

from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.problem.particles import max_log_kernel_ratio

#: The largest ``log(K_max / b)`` (nats) the dual solver takes: its tables and fields hold the
#: kernel over the bound, ``tilde K = K / b``, and its Newton steps their squares. Measured
#: on a head-on pair of 64-particle sets: float64 iterations reached the bound up to about 50
#: nats and ended away from it (stalled, reported infeasible) at 62; the augmented
#: Lagrangian, which works on log-overlaps, takes the problems beyond.
MAX_LOG_RATIO = 40.0
#: Beyond this ``log(K_max / b)`` the iteration runs in float64 (float32 met the bound to
#: 1e-5 at 32 nats, missed it by 0.5 % at 39 and stalled at 46).
MAX_LOG_RATIO_FLOAT32 = 25.0


def problem_error(problem: CouplingProblem) -> str | None:
    """Why :func:`~ergodic_dso.solvers.dual.solve_dual` does not take ``problem`` (``None``
    where it does)."""
    return _assess(problem)[0]


def _assess(problem: CouplingProblem) -> tuple[str | None, float]:
    """:func:`problem_error` and, where the checks reach it, the problem's
    :func:`~ergodic_dso.problem.particles.max_log_kernel_ratio` (``nan`` before)."""
    error = _shape_error(problem)
    if error is not None:
        return error, math.nan
    ratio = max_log_kernel_ratio(problem)
    if ratio > MAX_LOG_RATIO:
        return (
            f"solve_dual: the safety bound lies {ratio:.0f} nats (a factor {math.exp(ratio):.2g})"
            f" below the largest kernel value of a pair, beyond the {MAX_LOG_RATIO:g} nats its"
            " tables take; use method='al' (log-overlaps) for so small a bound"
        ), ratio
    return None, ratio


def _shape_error(problem: CouplingProblem) -> str | None:
    """What :func:`problem_error` finds before the kernel ratio."""
    if not isinstance(problem, CouplingProblem):
        return f"problem must be a CouplingProblem, got {type(problem).__name__}"
    if problem.divergence != "kl":
        return (
            "solve_dual: problem.divergence must be 'kl' (the importance-weight KL), got "
            f"{problem.divergence!r}"
        )
    if problem.aggregate:
        return "solve_dual: problem.aggregate must be False (per-step constraints)"
    if problem.smoothness != 0:
        return (
            "solve_dual: problem.smoothness must be 0 (the steps are solved independently), "
            f"got {problem.smoothness}"
        )
    if problem.motion is not None:
        return (
            "solve_dual: problem.motion must be None (the steps are solved independently); "
            "plans that are motions use optimize='trajectory-weights' with "
            "method='trajectory-dual'"
        )
    for i, q in enumerate(problem.init):
        if not isinstance(q, ParticlePreference):
            return (
                f"solve_dual: problem.init[{i}] must be a ParticlePreference, got "
                f"{type(q).__name__}"
            )
        mode = problem.modes[i]
        if mode not in ("weights", "fixed"):
            return (
                f"solve_dual: optimize[{i}] must be 'weights' or 'fixed' (positions fixed), "
                f"got {mode!r}"
            )
        if mode == "weights":
            ref = problem.references[i]
            same = isinstance(ref, ParticlePreference) and (
                ref.particles is q.particles
                or (
                    ref.particles.shape == q.particles.shape
                    and bool(torch.equal(ref.particles, q.particles))
                )
            )
            if not same:
                return (
                    f"solve_dual: agent {i} must be reweighted on its reference's particles "
                    "(problem.references[i] holds other particles than problem.init[i])"
                )
    return None


def check_problem(problem: CouplingProblem) -> float:
    """Raise :func:`problem_error`'s reason as a ``ValueError``; else return the problem's
    :func:`~ergodic_dso.problem.particles.max_log_kernel_ratio`."""
    error, ratio = _assess(problem)
    if error is not None:
        raise ValueError(error)
    return ratio
