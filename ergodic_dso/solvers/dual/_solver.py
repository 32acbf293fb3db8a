"""``solve_dual``: the options, the tables, the loop and its :class:`SolveResult`
(:mod:`ergodic_dso.solvers.dual`)."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.measures.divergences import kl_weights
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.solvers.dual._check import MAX_LOG_RATIO_FLOAT32, check_problem
from ergodic_dso.solvers.dual._fused import use_fused
from ergodic_dso.solvers.dual._loop import LoopOptions, Outcome, run_loop
from ergodic_dso.solvers.dual._tables import NEG, Tables, build_tables
from ergodic_dso.solvers.result import SolveResult, Status, build_result, max_violation
from ergodic_dso.solvers.warm import check_warm_start


def _init_weights(problem: CouplingProblem, warm) -> list[Tensor | None]:
    """Starting log-weights per agent: free agents from the warm start (checked as
    :func:`ergodic_dso.solve` checks it, :func:`~ergodic_dso.solvers.warm.check_warm_start`),
    ``None`` without one."""
    out: list[Tensor | None] = [None] * problem.A
    prefs = check_warm_start(problem, warm)
    if prefs is None:
        return out
    for i in problem.free_agents:
        w, q = prefs[i], problem.init[i]
        lw = w.log_weights.detach().to(dtype=q.dtype, device=q.device)
        out[i] = lw - torch.logsumexp(lw, -1, keepdim=True)
    return out


def solve_dual(
    problem: CouplingProblem,
    warm_start: SolveResult | Sequence[Preference] | None = None,
    multipliers: Tensor | None = None,
    tol: float = 1e-4,
    max_iter: int = 200,
    dtype: torch.dtype | None = None,
    progress: bool = False,
    gtol: float | None = None,
    tau: float = 0.5,
    penalty: float = 10.0,
    accelerate: bool = True,
    max_newton: int = 10,
    backend: str = "auto",
) -> SolveResult:
    """Solve a weights-only particle coupling problem by exact-dual SCP (module docstring).

    Parameters
    ----------
    problem : CouplingProblem
        Every agent a :class:`ParticlePreference` with ``optimize`` ``"weights"`` or
        ``"fixed"`` (free agents on their reference's particles), ``divergence="kl"``,
        ``aggregate=False``, ``smoothness=0``.
    warm_start : SolveResult or sequence of Preference, optional
        Starting weights for the free agents (particle sets of their numbers of particles,
        refused otherwise, as by ``solve``); a result's multipliers are reused, when they
        have this problem's layout, unless ``multipliers`` is given.
    multipliers : Tensor (C,), optional
        Starting multipliers in the layout of :meth:`CouplingProblem.constraint_values`
        (pairs x steps, then agents x steps for walls) and the augmented Lagrangian's
        convention (for ``log <P_i, P_j> - log b`` and ``P_i(W) / p_wall - 1``), i.e.
        :attr:`SolveResult.multipliers` of this solver or of ``method="al"``.
    tol : float
        Largest relative violation ``max(value / bound - 1)`` accepted.
    max_iter : int
        Outer iterations; each costs one pass over the kernel tables.
    dtype : torch.dtype, optional
        Working precision, of the kernel tables and of the iteration: ``torch.float32``
        (default for ``tol >= 1e-5``; an overlap to about ``1e-6`` relative) or
        ``torch.float64`` (default for smaller ``tol``, and for a bound more than
        :data:`~ergodic_dso.solvers.dual._check.MAX_LOG_RATIO_FLOAT32` nats below the
        largest kernel value of a pair). The result has the problem's dtype.
    progress : bool
        Show a tqdm bar.
    gtol : float, optional
        Stationarity tolerance, default ``sqrt(tol)``, on ``r_t = sqrt(sum_i sum_n w_n ((1 +
        tau) (log w'_n - log w_n))^2)`` per step: the Fisher norm of the undamped subproblem
        step, zero exactly at a KKT point. Step ``t`` is done (and left alone) when its
        violation is at most ``tol`` and ``r_t <= gtol min(1, max(0.1, sqrt(2 KL_t)))``,
        ``KL_t`` its objective (relative where that is small).
    tau : float
        Weight of the proximal term ``tau KL(w' || w)`` (damping, > 0).
    penalty : float
        Weight ``rho`` of the quadratic penalty in the merit of the accelerated step.
    accelerate : bool
        Take the two-direction model step (default) instead of the subproblem's solution.
    max_newton : int
        Projected Newton steps on the dual per outer iteration, at most.
    backend : {"auto", "numba", "torch"}
        The kernels of the hot loops: ``"numba"`` the fused CPU kernels
        (:mod:`ergodic_dso.solvers.dual._fused`: one sweep per block builds its table and
        both products, one pass reads each table once, the dual's Newton steps compiled),
        ``"torch"`` tensor operations (any device), ``"auto"`` (default) numba where it is
        installed and the problem is on the CPU, else torch. The two agree to the working
        precision's rounding (``tests/solvers/test_fused.py``).

    Returns
    -------
    SolveResult
        ``evaluations`` counts passes over the kernel tables (one pass computes ``tilde K
        w_j`` and ``tilde K^T w_i`` for the blocks in the iteration, or checks the overlaps
        of the others), ``iterations`` the outer iterations, ``inner_iterations`` the Newton
        steps on the dual, ``multipliers`` the augmented Lagrangian's convention (``lam s``
        for a pair, ``lam`` for a wall).

    Raises
    ------
    ValueError
        For an unsupported problem or bad options (naming them), a bound that the fixed
        particles cannot meet at some step (naming the agents and the step), or a bound
        more than :data:`~ergodic_dso.solvers.dual._check.MAX_LOG_RATIO` nats below the
        largest kernel value (``method="al"`` takes those).
    """
    t0 = time.perf_counter()
    ratio = check_problem(problem)
    if isinstance(tol, bool) or not (isinstance(tol, (int, float)) and 0 < tol < 1):
        raise ValueError(f"tol must be a number in (0, 1), got {tol!r}")
    if isinstance(max_iter, bool) or not (isinstance(max_iter, int) and max_iter >= 1):
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    if dtype not in (None, torch.float32, torch.float64):
        raise ValueError(f"dtype must be None, torch.float32 or torch.float64, got {dtype!r}")
    if isinstance(tau, bool) or not (isinstance(tau, (int, float)) and tau > 0):
        raise ValueError(f"tau must be a positive number, got {tau!r}")
    if isinstance(penalty, bool) or not (isinstance(penalty, (int, float)) and penalty >= 0):
        raise ValueError(f"penalty must be a non-negative number, got {penalty!r}")
    if gtol is None:
        gtol = math.sqrt(tol)
    if isinstance(gtol, bool) or not (isinstance(gtol, (int, float)) and gtol > 0):
        raise ValueError(f"gtol must be a positive number, got {gtol!r}")
    if isinstance(max_newton, bool) or not (isinstance(max_newton, int) and max_newton >= 1):
        raise ValueError(f"max_newton must be a positive integer, got {max_newton!r}")
    fused = use_fused(backend, problem.device)
    if multipliers is not None and not isinstance(multipliers, Tensor):
        raise ValueError(f"multipliers must be a Tensor, got {type(multipliers).__name__}")
    wide = ratio > MAX_LOG_RATIO_FLOAT32
    if dtype == torch.float32 and wide:
        raise ValueError(
            f"dtype must be torch.float64 or None for this problem, got {dtype}: its bound lies "
            f"more than {MAX_LOG_RATIO_FLOAT32:g} nats below the largest kernel value"
        )
    single = tol >= 1e-5 and not wide
    wdt = dtype if dtype is not None else (torch.float32 if single else torch.float64)
    if multipliers is None and isinstance(warm_start, SolveResult):
        n = len(problem.pairs) * problem.T + (problem.A * problem.T if problem.walls else 0)
        if warm_start.multipliers.numel() == n:  # a result of another layout: ignored
            multipliers = warm_start.multipliers
    l0 = _init_weights(problem, warm_start)
    if not problem.free_agents:
        return _evaluate_only(problem, tol, t0)
    # subnormal weights make CPU arithmetic 10-20x slower: flush them (as solve() does)
    flushed = problem.device.type == "cpu" and torch.set_flush_denormal(True)
    try:
        # the iteration runs in inference mode (less per-op overhead than no_grad); the
        # result is built outside it, so that its tensors are ordinary ones
        with torch.inference_mode():
            tb = build_tables(problem, wdt, wdt, l0, fused)
            opts = LoopOptions(
                tol=float(tol),
                max_iter=max_iter,
                progress=progress,
                gtol=float(gtol),
                tau=float(tau),
                rho=float(penalty),
                accelerate=bool(accelerate),
                max_newton=max_newton,
            )
            out = run_loop(problem, tb, multipliers, opts)
        with torch.no_grad():
            return _finish(problem, tb, out, t0)
    finally:
        if flushed:
            torch.set_flush_denormal(False)


def _evaluate_only(problem: CouplingProblem, tol: float, t0: float) -> SolveResult:
    """No free agent: the constraints are constants, evaluated by the problem itself."""
    prefs = [q.detach() for q in problem.init]
    with torch.no_grad():
        viol = problem.violation_report(prefs)
    n = len(problem.pairs) * problem.T + (problem.A * problem.T if problem.walls else 0)
    return build_result(
        prefs,
        0.0,
        viol,
        torch.zeros(n, dtype=problem.dtype, device=problem.device),
        status=Status.CONVERGED if max_violation(viol) <= tol else Status.INFEASIBLE,
        started=t0,
        message="no free agent; constraints evaluated only",
    )


def _finish(problem: CouplingProblem, tb: Tables, out: Outcome, t0: float) -> SolveResult:
    """The :class:`SolveResult` of the loop's outcome ``out``: preferences, the KL objective
    as the problem computes it, violations and multipliers in the problem's layout (cold
    blocks from their last check, pruned blocks exactly 0)."""
    l, s, lam_e = out.l, out.s, out.lam_e
    T, F, A = tb.T, len(tb.free), problem.A
    pdt, dev = problem.dtype, tb.lv.device
    l3 = torch.where(tb.usable & (l > 0.5 * NEG), l, -math.inf).reshape(F, T, -1)
    prefs: list[Preference] = []
    normal = None  # every free agent's rows normalised at once where none is padded
    free = [problem.init[a] for a in tb.free]
    if F and all(q.N == l3.shape[-1] for q in free):
        normal = l3.to(torch.float64)
        normal = normal - torch.logsumexp(normal, -1, keepdim=True)
        normal = normal.to(problem.dtype)  # (F, T, N): each agent's rows a view
    for a, q in enumerate(problem.init):
        if a in tb.free:
            if normal is not None:
                lw = normal[tb.free.index(a)].to(q.dtype)
            else:
                lw = l3[tb.free.index(a), :, : q.N].to(torch.float64)
                lw = (lw - torch.logsumexp(lw, -1, keepdim=True)).to(q.dtype)
            x, h = q.particles.detach(), q.bandwidth.detach()
            prefs.append(ParticlePreference._trusted(x, lw, h))
        else:
            prefs.append(q.detach())
    obj = _objective(problem, tb, prefs, normal) if F else 0.0
    P = len(problem.pairs)
    nh, nx = tb.hot.bt.numel(), tb.xt.numel()
    s = s.to(pdt)
    lam_e = lam_e.to(pdt)
    rel = (s - 1.0).clamp_min(0.0)
    violations: dict[str, Tensor] = {}
    parts = []
    if P:
        ov = torch.zeros(P, T, dtype=pdt, device=dev)
        ov[tb.hot.bpair, tb.hot.bt] = rel[:nh]
        alive = tb.cold_alive
        cold_rel = (tb.s_cold[alive].to(pdt) - 1.0).clamp_min(0.0)
        ov[tb.cold.bpair[alive], tb.cold.bt[alive]] = cold_rel
        ov[tb.xpair, tb.xt] = rel[nh : nh + nx]
        violations["overlap"] = ov
        mp = torch.zeros(P, T, dtype=pdt, device=dev)
        mp[tb.hot.bpair, tb.hot.bt] = lam_e[:nh] * s[:nh]
        mp[tb.xpair, tb.xt] = lam_e[nh : nh + nx] * s[nh : nh + nx]
        parts.append(mp.reshape(-1))
    if problem.walls is not None:
        wv = torch.zeros(A, T, dtype=pdt, device=dev)
        wv[tb.wagent, tb.wt] = rel[nh + nx :]
        violations["wall"] = wv
        mw = torch.zeros(A, T, dtype=pdt, device=dev)
        mw[tb.wagent, tb.wt] = lam_e[nh + nx :]
        parts.append(mw.reshape(-1))
    mult = torch.cat(parts) if parts else torch.zeros(0, dtype=pdt, device=dev)
    return build_result(
        prefs,
        obj,
        violations,
        mult,
        status=out.status,
        started=t0,
        history=out.history,
        iterations=out.iterations,
        inner_iterations=out.inner_iterations,
        evaluations=out.passes,
        message=out.message,
    )


def _objective(problem: CouplingProblem, tb: Tables, prefs: list[Preference],
               lw: Tensor | None) -> float:  # fmt: skip
    """The KL objective ``sum_i sum_t sum_n w_n (log w_n - log v_n)`` of the result, as
    :meth:`~ergodic_dso.problem.coupling.CouplingProblem.divergence_terms` evaluates it
    (``kl``'s importance-weight form, :func:`~ergodic_dso.measures.divergences.kl_weights`:
    the dual takes only agents reweighted on their reference's particles), for every free
    agent's log-weights ``lw (F, T, N)`` at once (the same bits as agent by agent); the
    problem's own evaluation where ``lw`` is ``None`` (agents of unequal particle counts)."""
    if lw is None:
        return float(problem.divergence_terms(prefs).sum())
    lv = torch.stack([problem.references[a].log_weights for a in tb.free])
    return float(kl_weights(lw, lv).sum())


def _warm_problems() -> list[CouplingProblem]:
    """Two small per-step problems whose solves call every kernel of the fused path: a
    pair (one constraint per step: the scalar dual) and three agents in a crossing (the
    matrix dual, cold blocks and their checks)."""
    g = torch.Generator().manual_seed(0)
    T, N = 4, 12
    t = torch.linspace(0.0, 1.0, T, dtype=torch.float64)[:, None, None]
    out = []
    for A in (2, 3):
        parts = []
        for a in range(A):
            ang = torch.tensor(2 * math.pi * a / A, dtype=torch.float64)
            start = torch.stack([ang.cos(), ang.sin()])
            x = start * (1.0 - 2.0 * t) + 0.3 * torch.randn(T, N, 2, generator=g,
                                                            dtype=torch.float64)  # fmt: skip
            parts.append(ParticlePreference(x, None, 0.2))
        out.append(CouplingProblem(parts, max_overlap=0.05))
    return out


def compile_kernels() -> float:
    """Compile now, or load from numba's cache, the fused kernels of :func:`solve_dual`
    and its compiled loop for float32 and float64 (by solving two small problems, cold and
    warm-started as a receding horizon re-plans), so that no planning call pays it (about
    half a minute on a fresh install, under a second from the cache); returns the seconds
    it took (0 without numba)."""
    from ergodic_dso.solvers.dual import _fused

    if _fused.kernels() is None:
        return 0.0
    t0 = time.perf_counter()
    K = _fused.kernels()
    for problem in _warm_problems():
        for dtype in (torch.float32, torch.float64):
            first = solve_dual(problem, dtype=dtype, backend="numba", max_iter=3)
            solve_dual(problem, warm_start=first, dtype=dtype, backend="numba")
    # the cold blocks' grid bounds (used only where the cold blocks are many and large)
    one, f8 = np.zeros(1, dtype=np.int64), torch.float64
    _fused.tile_bounds(torch.zeros(1, 1, 2, 2, dtype=f8), torch.zeros(1, 1, 2, dtype=f8),
                       torch.ones(1, 1, 2, dtype=f8), torch.ones(1, 1, 1, 2, dtype=f8),
                       torch.from_numpy(one), torch.from_numpy(one), torch.from_numpy(one),
                       torch.ones(1, dtype=f8), torch.zeros(1, dtype=f8), torch.float32,
                       2)  # fmt: skip
    for dt in (np.float32, np.float64):  # the pass from Python (blocks that join the passes)
        K.pass_blocks(np.ones((1, 2, 2), dtype=dt), one, one, one, np.ones((1, 1, 2), dtype=dt),
                      np.ones(1, dtype=np.bool_), np.zeros((1, 1, 2), dtype=dt),
                      np.zeros((1, 1, 2), dtype=dt))  # fmt: skip
    return time.perf_counter() - t0
