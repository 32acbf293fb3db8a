"""``solve(problem, method="trajectory-dual")``: particle plans that are motions.

A :class:`~ergodic_dso.CouplingProblem` whose particle agents are optimised with one weight
per trajectory sample (``optimize="trajectory-weights"``, as DistNav and BRNE do) and whose
``motion`` asks for the speed bound and the sub-step checks is a problem in one weight vector
per agent with constraints at ``S = T + k T`` check times: the steps and the sub-steps of
every interval (:mod:`ergodic_dso.problem.motion`), the first from the current positions,
its pair rows against :meth:`~ergodic_dso.CouplingProblem.first_interval_log_bounds` and
its wall rows where :meth:`~ergodic_dso.CouplingProblem.first_interval_checked` checks
them (elsewhere the wall mass counts zero). It is handed to
:func:`~ergodic_dso.solvers.trajectory_dual.solve_trajectory_weights`.

**Why the speed bound needs no constraint.** The weighted mean ``sum_n w_n x_n^t`` of
trajectories that each move at most ``l`` per step moves at most ``l`` per step, for any
weights (the set of such paths is convex). So the samples of every free agent must be
speed-feasible (:func:`~ergodic_dso.problem.motion.project_trajectories` makes them so); this is
checked, and the speed of the planned means is reported like every other constraint. The
same holds for an acceleration bound (``motion.max_turn``): the samples must change their
step by at most ``a dt^2``, and then so does the weighted mean.

**Why shared weights.** Per-step weights that change freely from step to step let the
surrogate's mean jump between samples on either side of a person; one weight per sample
keeps each plan a mixture of whole trajectories, so its mean is a motion whatever the
weights, and the particles move on straight lines between the steps (the sub-step checks
see the same weights).
"""

from __future__ import annotations

import math
import time

import torch
from torch import Tensor

from ergodic_dso._compat import optional_module
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.measures._boxes import box_mass_iso as _box_mass_iso
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.problem.motion import accel_rows, interpolate
from ergodic_dso.problem.particles import max_log_kernel_ratio
from ergodic_dso.solvers.result import SolveResult, Status, build_result, max_violation
from ergodic_dso.solvers.trajectory_dual import (
    TrajectoryWeightsProblem,
    dual_backend,
    solve_trajectory_weights,
)
from ergodic_dso.solvers.trajectory_dual import compile_kernels as _compile_dual
from ergodic_dso.solvers.warm import check_warm_start

__all__ = ["compile_kernels", "solve_trajectory_dual"]

#: The largest ``log(K_max / b)`` (nats, :func:`~ergodic_dso.problem.particles.
#: max_log_kernel_ratio`) taken, in float32 and float64: the tables hold ``K / b`` in the
#: problem's dtype. Measured on a head-on pair of 64-sample sets: float64 met the bound to
#: 0.3 % up to 97 nats and stalled at 120 (reported infeasible) and 189; float32 met it at
#: 74 nats and overflowed at 97.
MAX_LOG_RATIO = {torch.float32: 60.0, torch.float64: 90.0}


def problem_error(problem: CouplingProblem, tol: float = 1e-2) -> str | None:
    """Why :func:`solve_trajectory_dual` does not take ``problem`` at ``tol`` (``None``
    where it does): the structure (particles, ``"trajectory-weights"`` or ``"fixed"``, the
    KL, per-step constraints, no smoothness term) and speed-feasible samples."""
    if not isinstance(problem, CouplingProblem):
        return f"problem must be a CouplingProblem, got {type(problem).__name__}"
    if problem.divergence != "kl":
        return f"method='trajectory-dual' needs divergence='kl', got {problem.divergence!r}"
    if problem.aggregate:
        return "method='trajectory-dual' needs per-step constraints (aggregate=False)"
    if problem.smoothness != 0:
        return ("method='trajectory-dual' needs smoothness=0 (whole trajectories are "
                "weighted: the mean is as smooth as the samples)")
    for i, (q, m) in enumerate(zip(problem.init, problem.modes, strict=True)):
        if not isinstance(q, ParticlePreference):
            return (f"method='trajectory-dual': init[{i}] must be particles, got "
                    f"{type(q).__name__}")
        if m not in ("trajectory-weights", "fixed"):
            return (f"method='trajectory-dual': optimize[{i}] must be "
                    f"'trajectory-weights' or 'fixed', got {m!r}")
        if m == "fixed" and not bool((q.log_weights == q.log_weights[:1]).all()):
            return (f"method='trajectory-dual': the fixed agent {i} must have the same "
                    "weights at every step")
    limit = MAX_LOG_RATIO.get(problem.dtype, MAX_LOG_RATIO[torch.float32])
    ratio = max_log_kernel_ratio(problem)
    if ratio > limit:
        return (
            f"method='trajectory-dual': the safety bound lies {ratio:.0f} nats (a factor "
            f"{math.exp(ratio):.2g}) below the largest kernel value of a pair, beyond the "
            f"{limit:g} nats its tables take in {problem.dtype}; use method='al' "
            "(log-overlaps) for so small a bound"
        )
    return _samples_error(problem, tol)


def _samples_error(problem: CouplingProblem, tol: float) -> str | None:
    """Why the free agents' samples are not speed- or acceleration-feasible (``None`` where
    they are)."""
    mo = problem.motion
    if mo is None:
        return None
    for i in problem.free_agents:
        step = float(mo.max_step[i])
        if step == float("inf"):
            continue
        x = problem.init[i].particles
        prev = torch.cat([mo.start[i].to(x).expand(1, x.shape[1], -1), x[:-1]])
        longest = float(torch.linalg.vector_norm(x - prev, dim=-1).max())
        if longest > step * (1 + tol) ** 0.5:
            return (
                f"method='trajectory-dual': agent {i}'s samples move up to {longest:.3g} per "
                f"step, beyond motion.max_step {step:.3g}; make them speed-feasible with "
                "ergodic_dso.problem.motion.project_trajectories"
            )
    for i in problem.accel_agents():
        x = problem.init[i].particles
        n = x.shape[1]
        rows = accel_rows(
            x.transpose(0, 1), mo.start[i].to(x).expand(n, -1),
            mo.last_step[i].to(x).expand(n, -1), mo.max_turn[i].to(x).expand(n),
        )
        worst = float(rows.max())
        if worst > tol:
            turn = float(mo.max_turn[i])
            return (
                f"method='trajectory-dual': agent {i}'s samples change their step by up to "
                f"{turn * (1 + worst) ** 0.5:.3g}, beyond motion.max_turn {turn:.3g}; make "
                "them acceleration-feasible with ergodic_dso.problem.motion."
                "project_trajectories(..., last_step=, max_turn=)"
            )
    return None


def check_times(problem: CouplingProblem, p: ParticlePreference, i: int
                ) -> tuple[Tensor, Tensor]:
    """Agent ``i``'s particle positions ``(S, N, d)`` and widths ``(S,)`` at the check
    times: the ``T`` steps, then the sub-steps of the intervals ``t = 0..T-1`` (``j``-major,
    as :func:`~ergodic_dso.problem.motion.interpolate` orders them; interval 0 from the
    current position)."""
    mo = problem.motion
    if mo is None or not mo.substeps:
        return p.particles, p.bandwidth
    sub = interpolate(p, mo.start[i], mo.substeps)
    return torch.cat([p.particles, sub.particles]), torch.cat([p.bandwidth, sub.bandwidth])


def compile_kernels() -> float:
    """Compile (or load from numba's cache) the kernels of this solver: the table sweep and
    the subproblem dual (:func:`~ergodic_dso.solvers.trajectory_dual.compile_kernels`) and
    the particles' wall masses; returns the seconds it took (0 without numba)."""
    K = optional_module("ergodic_dso.measures._bvn2_numba")
    if K is None:
        return 0.0
    t0 = time.perf_counter()
    cells = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]], dtype=torch.float64)
    _particle_wall_mass(torch.zeros(2, 3, 2), torch.ones(2), cells, True)
    return time.perf_counter() - t0 + _compile_dual()


def _particle_wall_mass(x: Tensor, h: Tensor, cells: Tensor, compiled: bool) -> Tensor:
    """The wall mass of each particle at each check time, ``(S, N)``: of ``N(x[s, n],
    h[s]^2 I)`` in the cells (``x (S, N, d)``, ``h (S,)``), clamped to ``[0, 1]``; with
    ``compiled`` (the CPU, numba installed) in one sweep that skips the cells many
    deviations away (:func:`~ergodic_dso.measures._bvn2_numba.iso_masses`, within
    ``Phi(-9.17) = 2.4e-20`` per cell of the exact mass), else in tensor operations."""
    K = optional_module("ergodic_dso.measures._bvn2_numba") if compiled else None
    if K is None:
        return _box_mass_iso(x, h.unsqueeze(-1), cells).clamp(0.0, 1.0)
    S, N, d = x.shape
    means = x.detach().reshape(S * N, d).double().contiguous().numpy()
    std = h.detach().double().repeat_interleave(N).numpy()
    out = K.iso_masses(means, std, cells.detach().double().contiguous().numpy(),
                       math.sqrt(2.0 * K.NEGLIGIBLE))
    return torch.from_numpy(out).view(S, N).to(x.dtype).clamp_(0.0, 1.0)


def solve_trajectory_dual(
    problem: CouplingProblem,
    tol: float = 1e-2,
    max_iter: int = 200,
    warm_start=None,
    backend: str = "auto",
) -> SolveResult:
    """Solve a trajectory-weight particle problem (see the module docstring).

    Parameters
    ----------
    problem : CouplingProblem with particle agents in ``"trajectory-weights"`` or ``"fixed"``
        mode (``motion`` optional: without it the steps alone are checked)
    tol : float, allowed relative violation
    max_iter : int, iterations of the sequential convex programme
    warm_start : list of Preference or SolveResult, optional: start weights (step 0's of each
        free agent; a result's preferences)
    backend : ``"auto"``, ``"numba"`` or ``"torch"``: where the particles' wall masses, the
        table sweeps and the subproblem duals run
        (:func:`~ergodic_dso.solvers.trajectory_dual.dual_backend`)
    """
    t0 = time.perf_counter()
    error = problem_error(problem, tol)
    if error is not None:
        raise ValueError(error)
    compiled = dual_backend(backend, problem.device) is not None  # (named before any work)
    A, T = problem.A, problem.T
    k = 0 if problem.motion is None else problem.motion.substeps
    xs, hs = zip(*(check_times(problem, p, i) for i, p in enumerate(problem.init)), strict=True)
    S = xs[0].shape[0]
    log_ref = [problem.references[i].log_weights[0] if problem.modes[i] != "fixed"
               else problem.init[i].log_weights[0] for i in range(A)]
    log_init = [q.log_weights[0] for q in problem.init]
    warm_start = check_warm_start(problem, warm_start)
    if warm_start is not None:
        for i in problem.free_agents:
            w = warm_start[i]  # particles of agent i's number (checked)
            # a share of the reference keeps the warm start's support whole
            mixed = torch.logaddexp(w.log_weights[0].to(log_init[i]) + math.log1p(-1e-9),
                                    log_ref[i] + math.log(1e-9))
            log_init[i] = mixed - torch.logsumexp(mixed, 0)
    pairs = list(problem.pairs)
    first_walls = problem.first_interval_checked()[1]
    if pairs:
        lb = problem.pair_log_bounds()  # (P, T)
        sub = lb.repeat(1, k) if k else lb[:, :0]
        if k:  # the first interval's own bounds (+inf: unchecked)
            sub = sub.view(len(pairs), k, T).clone()
            sub[:, :, 0] = problem.first_interval_log_bounds().to(sub)[:, None]
            sub = sub.reshape(len(pairs), k * T)
        log_bounds = torch.cat([lb, sub], 1)
    else:
        log_bounds = torch.zeros(0, S, dtype=problem.dtype, device=problem.device)
    wall_mass = None
    if problem.walls is not None:
        cells = problem.walls.cells
        wall_mass = [
            _particle_wall_mass(xs[i], hs[i], cells, compiled)
            if problem.modes[i] != "fixed" else None
            for i in range(A)
        ]
        for i in range(A):
            if k and wall_mass[i] is not None and not bool(first_walls[i]):
                wall_mass[i][T::T] = 0.0  # an unchecked first interval: no mass counted
    tw = TrajectoryWeightsProblem(
        particles=list(xs),
        log_ref=[r - torch.logsumexp(r, 0) for r in log_ref],
        bandwidth=list(hs),
        free=[m != "fixed" for m in problem.modes],
        pairs=pairs,
        log_bounds=log_bounds,
        extra_var=0.0 if problem.collision_width is None else float(problem.collision_width) ** 2,
        wall_mass=wall_mass,
        max_wall_mass=problem.max_wall_mass,
        weight=float(T),
        log_init=[r - torch.logsumexp(r, 0) for r in log_init],
    )
    res = solve_trajectory_weights(tw, tol=tol, max_iter=max_iter, backend=backend)
    prefs = [
        q.with_weights(lw.to(q.dtype).expand(T, -1)) if problem.modes[i] != "fixed" else q
        for i, (q, lw) in enumerate(zip(problem.init, res.log_weights, strict=True))
    ]
    violations = _report(problem, prefs, res, k)
    status = Status(res.status)
    if status is Status.CONVERGED and max_violation(violations) > tol:
        status = Status.MAX_ITERATIONS
    return build_result(
        [p.detach() for p in prefs],
        float(res.objective),
        violations,
        torch.zeros(0, dtype=problem.dtype),
        status=status,
        started=t0,
        iterations=res.iterations,
        evaluations=res.iterations,
        message=f"trajectory-weight dual: {res.status}",
    )


def _report(problem: CouplingProblem, prefs, res, k: int) -> dict[str, Tensor]:
    """Relative violations per family from the solver's ratios (exact on the blocks it
    built; pruned blocks are provably below their bound) and the planned means' speeds."""
    T = problem.T
    out: dict[str, Tensor] = {}
    if problem.pairs:
        ratio = res.overlaps.to(torch.float64)
        out["overlap"] = (ratio[:, :T] - 1.0).clamp_min(0.0)
        if k:
            sub = (ratio[:, T:] - 1.0).clamp_min(0.0).view(len(problem.pairs), k, T).clone()
            sub[~problem.first_interval_checked()[0].to(sub.device), :, 0] = 0.0
            out["substep_overlap"] = sub.flatten(0, 1)
    if problem.walls is not None and res.wall_ratio is not None:
        wr = res.wall_ratio.to(torch.float64)
        free = torch.tensor([m != "fixed" for m in problem.modes])
        rel = (wr - 1.0).clamp_min(0.0) * free[:, None]
        out["wall"] = rel[:, :T]
        if k:
            out["substep_wall"] = rel[:, T:].reshape(problem.A * k, T)
    if problem.motion is not None:
        rows = [n for n, _ in problem.motion_rows()]
        if "speed" in rows:
            from ergodic_dso.problem.motion import speed_rows

            agents = problem.speed_agents()
            M = torch.stack([prefs[i].mean() for i in agents])
            mo = problem.motion
            out["speed"] = speed_rows(M, mo.start[agents], mo.max_step[agents]).clamp_min(0.0)
        if "accel" in rows:
            agents = problem.accel_agents()
            M = torch.stack([prefs[i].mean() for i in agents])
            mo = problem.motion
            out["accel"] = accel_rows(
                M, mo.start[agents], mo.last_step[agents], mo.max_turn[agents]
            ).clamp_min(0.0)
    return out
