"""Warm starts of a solve: preferences, multipliers and curvature carried from one solve to
the next (a receding-horizon re-plan shifts them by the steps the agents moved), and the
choice among candidate warm starts."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from ergodic_dso._validation import ArgumentTypeError, describe
from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.solvers.result import SolveResult

__all__ = [
    "WarmStart",
    "check_warm_start",
    "init_for",
    "receding_candidates",
    "select_warm",
    "shift_curvature",
    "shift_multipliers",
    "shift_preference",
]


def shift_preference(p: Preference, steps: int = 1) -> Preference:
    """Shift a preference ``steps`` ahead for a receding-horizon warm start.

    Step ``t`` of the result is step ``t + steps`` of ``p``; the last step is repeated
    (Gaussian means extrapolated at their last velocity), so ``T`` is kept.
    """
    if steps < 0:
        raise ValueError(f"steps must be non-negative, got {steps}")
    if steps == 0:
        return p
    if isinstance(p, GaussianPreference):
        m, c = p.mean(), p.covariance()
        vel = m[-1] - m[-2] if p.T >= 2 else torch.zeros_like(m[-1])
        tail = m[-1] + vel * torch.arange(1, steps + 1, dtype=m.dtype, device=m.device)[:, None]
        mean = torch.cat([m[steps:], tail])[: p.T]
        cov = torch.cat([c[steps:], c[-1:].expand(steps, -1, -1)])[: p.T]
        return GaussianPreference(mean, cov, validate=False)
    if isinstance(p, ParticlePreference):
        x, lw, h = p.particles, p.log_weights, p.bandwidth
        x = torch.cat([x[steps:], x[-1:].expand(steps, -1, -1)])[: p.T]
        lw = torch.cat([lw[steps:], lw[-1:].expand(steps, -1)])[: p.T]
        h = torch.cat([h[steps:], h[-1:].expand(steps)])[: p.T]
        return ParticlePreference(x, lw, h, validate=False)
    raise ValueError(f"cannot shift a {type(p).__name__}")


def shift_multipliers(multipliers: Tensor, T: int, steps: int = 1) -> Tensor:
    """Per-step multipliers shifted like :func:`shift_preference`, for a receding-horizon
    warm start: rows of ``T`` (pairs x steps, then agents x steps, the layout of
    :meth:`CouplingProblem.constraint_values`); step ``t`` takes step ``t + steps``'s, the
    last repeated. Warm-starting from the shifted preferences with unshifted (or zero)
    multipliers saves almost nothing; with both shifted the next solve starts near its
    optimum."""
    if multipliers.numel() == 0 or multipliers.numel() % T:
        return multipliers
    rows = multipliers.reshape(-1, T)
    return torch.cat([rows[:, steps:], rows[:, -1:].expand(-1, steps)], 1).flatten()


def shift_curvature(curvature: Tensor | None, steps: int = 1) -> Tensor | None:
    """Per-step inverse Hessians ``(T, B, B)`` (:attr:`SolveResult.curvature`) shifted like
    :func:`shift_preference` for a receding-horizon warm start: step ``t`` takes step ``t +
    steps``'s, the last repeated."""
    if curvature is None or steps == 0:
        return curvature
    H = curvature
    return torch.cat([H[steps:], H[-1:].expand(min(steps, H.shape[0]), -1, -1)])[: H.shape[0]]


class WarmStart(NamedTuple):
    """One candidate warm start of :func:`~ergodic_dso.solve` (option ``candidates``).

    Attributes
    ----------
    preferences : list[Preference], one per agent
    multipliers : Tensor (C,) or None
    curvature : Tensor (T, B, B) or None, per-step inverse Hessians
        (:attr:`SolveResult.curvature`)
    """

    preferences: Sequence[Preference]
    multipliers: Tensor | None = None
    curvature: Tensor | None = None


def receding_candidates(result: SolveResult, T: int, steps: int = 1) -> list[WarmStart]:
    """The two warm starts of a receding-horizon re-plan from the previous ``result``: shifted
    by ``steps`` (:func:`shift_preference`, :func:`shift_multipliers`,
    :func:`shift_curvature`: the agents moved along the plan) and as it is (they did not:
    a stand-off)."""
    prefs = list(result.preferences)
    shifted = [
        shift_preference(p, steps) if isinstance(p, GaussianPreference) else p for p in prefs
    ]
    return [
        WarmStart(
            shifted,
            shift_multipliers(result.multipliers, T, steps),
            shift_curvature(result.curvature, steps),
        ),
        WarmStart(prefs, result.multipliers, result.curvature),
    ]


def select_warm(prob: CouplingProblem, candidates: Sequence[WarmStart], blocks, mu: float):
    """The warm start assembled from ``candidates``: per time step for step-separable
    problems (``blocks`` not ``None``), else as a whole, the candidate of the smallest KKT
    residual at the starting penalty ``mu``,

    .. math:: r_t = \\| \\nabla_{x_t} L_\\mu(x, \\lambda) \\|_\\infty + \\max_{c \\in t}
              v_c(x),

    the Lagrangian gradient ``grad f + J^T max(0, lam + mu g)`` of the step's variables plus
    the step's largest relative violation ``v_c`` (zero at a KKT point of the new problem).
    One evaluation per candidate. Returns the flat variables, the multipliers, the curvature
    and the number of evaluations made.
    """
    xs, lams, curvs, scores = [], [], [], []
    T = prob.T
    for cand in candidates:
        init = init_for(prob, cand.preferences)
        x = torch.cat([v.detach().reshape(-1) for v in prob.variables(init)])
        st, vjp = prob.evaluate_vjp(x)
        g = st.constraints.detach()
        C = g.numel()
        lam = torch.zeros(C, dtype=prob.dtype, device=prob.device)
        if cand.multipliers is not None and cand.multipliers.numel() == C:
            lam = cand.multipliers.detach().to(lam).clamp_min(0.0)
        with torch.no_grad():
            grad = vjp(1.0, (lam + mu * g).clamp_min(0.0)).abs()
            viol = prob.relative_violation(g)
            if blocks is not None:
                score = grad[blocks].amax(-1)
                if C and C % T == 0:
                    score = score + viol.reshape(-1, T).amax(0)
            else:
                score = grad.amax() + (viol.amax() if C else 0.0)
        if not bool(torch.isfinite(score).all()):
            score = torch.full_like(score, math.inf)
        xs.append(x)
        lams.append(lam)
        curvs.append(cand.curvature)
        scores.append(score)
    S = torch.stack(scores)  # (K, T) or (K,)
    if blocks is None or S.dim() == 1:
        k = int(S.reshape(len(candidates), -1).sum(-1).argmin())
        return xs[k], lams[k], curvs[k], len(candidates)
    pick = S.argmin(0)  # (T,)
    x = xs[0].clone()
    lam = lams[0].clone()
    for k in range(1, len(candidates)):
        sel = pick == k
        if not bool(sel.any()):
            continue
        x[blocks[sel]] = xs[k][blocks[sel]]
        if lam.numel() and lam.numel() % T == 0:
            lam.view(-1, T)[:, sel] = lams[k].view(-1, T)[:, sel]
    curv = None
    if all(c is not None and c.shape == curvs[0].shape for c in curvs):
        curv = curvs[0].clone()
        for k in range(1, len(candidates)):
            sel = pick == k
            curv[sel] = curvs[k][sel]
    return x, lam, curv, len(candidates)


def check_warm_start(problem: CouplingProblem, warm: object) -> list[Preference] | None:
    """The preferences of a warm start (a :class:`SolveResult`'s, or the sequence given),
    refused unless they can start ``problem``: one :class:`Preference` per agent, each of
    the problem's ``(T, d)``, and each free agent's in the representation it is optimised
    in: a :class:`GaussianPreference` for a Gaussian agent, a :class:`ParticlePreference`
    for a particle agent, with the same number of particles when only the weights are
    optimised (``"weights"``, ``"trajectory-weights"``: the weights are those of the
    problem's particles). A fixed agent's entry is not used. A warm start is a solution of
    a problem like this one; one of another representation is not converted (which particles
    or moments to take is the caller's choice: ``ParticlePreference.from_preference``, or
    ``GaussianPreference(p.mean(), p.covariance())``).

    Raises ``TypeError`` (also a ``ValueError``) for a wrong type or representation,
    ``ValueError`` for another number of agents, ``(T, d)`` or number of particles.
    """
    if warm is None:
        return None
    prefs = warm.preferences if isinstance(warm, SolveResult) else warm
    if isinstance(prefs, (Preference, Tensor, str, bytes)) or not hasattr(prefs, "__len__"):
        raise ArgumentTypeError(
            f"warm_start must be a SolveResult or a list of {problem.A} preferences, got "
            f"{describe(warm)}"
        )
    prefs = list(prefs)
    if len(prefs) != problem.A:
        raise ValueError(f"warm_start must hold {problem.A} preferences, got {len(prefs)}")
    for i, w in enumerate(prefs):
        if not isinstance(w, Preference):
            raise ArgumentTypeError(f"warm_start[{i}] must be a Preference, got {describe(w)}")
        if (w.T, w.d) != (problem.T, problem.d):
            raise ValueError(
                f"warm_start[{i}] must have the problem's (T, d) = {(problem.T, problem.d)}, "
                f"got {(w.T, w.d)}"
            )
    for i in problem.free_agents:
        w, q, mode = prefs[i], problem.init[i], problem.modes[i]
        kind = GaussianPreference if isinstance(q, GaussianPreference) else ParticlePreference
        if not isinstance(w, kind):
            raise ArgumentTypeError(
                f"warm_start[{i}] must be a {kind.__name__}: agent {i} is optimised as "
                f"{mode!r} on a {type(q).__name__}, got a {type(w).__name__} (a warm start "
                "is not converted to another representation; convert it first)"
            )
        if mode in ("weights", "trajectory-weights") and w.N != q.N:
            raise ValueError(
                f"warm_start[{i}] must hold agent {i}'s {q.N} particles (only their weights "
                f"are optimised, {mode!r}), got {w.N}"
            )
    return prefs


def init_for(problem: CouplingProblem, warm: Sequence[Preference] | None) -> list[Preference]:
    """Initial preferences: the problem's, with each free agent's replaced by the warm
    start's (checked by :func:`check_warm_start`; for weights-only particles its weights on
    the problem's particles)."""
    init = list(problem.init)
    warm = check_warm_start(problem, warm)
    if warm is None:
        return init
    for i in problem.free_agents:
        w, q = warm[i], init[i]
        if isinstance(q, ParticlePreference):
            if problem.modes[i] == "weights":
                init[i] = q.with_weights(w.log_weights.to(q.dtype), normalize=True)
            elif problem.modes[i] == "trajectory-weights":
                lw = w.log_weights[:1].to(q.dtype).expand(q.T, -1)
                init[i] = q.with_weights(lw, normalize=True)
            else:
                init[i] = ParticlePreference(
                    w.particles, w.log_weights, q.bandwidth, validate=False
                )
        else:
            init[i] = w.to(dtype=q.dtype, device=q.device)
    return init
