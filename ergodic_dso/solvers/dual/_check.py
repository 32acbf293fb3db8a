"""Which problems the dual solver takes (:mod:`ergodic_dso.solvers.dual`)."""

from __future__ import annotations

import torch

from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.problem.coupling import CouplingProblem


def problem_error(problem: CouplingProblem) -> str | None:
    """Why :func:`~ergodic_dso.solvers.dual.solve_dual` does not take ``problem`` (``None``
    where it does)."""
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


def check_problem(problem: CouplingProblem) -> None:
    error = problem_error(problem)
    if error is not None:
        raise ValueError(error)
