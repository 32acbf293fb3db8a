"""Solvers for :class:`~ergodic_dso.CouplingProblem`.

``solve(problem, method="al")`` is the front door; it returns a :class:`SolveResult`.

* ``"al"``: augmented Lagrangian, Powell-Hestenes-Rockafellar form for inequalities
  ``g(x) <= 0``:

  .. math:: L_\\mu(x, \\lambda) = f(x) + \\frac{1}{2\\mu} \\sum_c
            \\left(\\max(0, \\lambda_c + \\mu g_c(x))^2 - \\lambda_c^2\\right)

  minimised over ``x`` by L-BFGS with a strong Wolfe line search (deterministic), then
  ``lambda <- max(0, lambda + mu g(x))``; the penalty ``mu`` grows by ``penalty_growth``
  whenever the violation has not fallen to a quarter of the previous one. Stops when the
  relative violation of every constraint is at most ``tol`` and the objective has settled.
  Reports ``"infeasible"`` when the penalty reaches ``max_penalty`` with the constraints
  still violated.
* ``"ibr"``: the iterative best response of earlier sample-based work (DistNav):
  multiplicative weight updates ``w_i <- wbar_i exp(-beta sum_j K_ij w_j / b_ij)``,
  normalised, agent by agent, with no constraint. A baseline on particle problems.

References: Nocedal & Wright, *Numerical Optimization*, 2nd ed., section 17.4 (PHR
augmented Lagrangian); Sun, Baldini, Trautman, Murphey, *Move Beyond Trajectories:
Distribution Space Coupling for Crowd Navigation*, RSS 2021 (iterative best response).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ergodic_dso.preferences import GaussianPreference, ParticlePreference, Preference
from ergodic_dso.problem import CouplingProblem

__all__ = ["SOLVERS", "SolveResult", "shift_multipliers", "shift_preference", "solve"]


@dataclass
class SolveResult:
    """Outcome of a solve.

    Attributes
    ----------
    preferences : list[Preference]
        Optimised preferences, one per agent (agent 0 is the robot), detached.
    objective : float
        ``sum_i sum_t D(P_i^t || Pbar_i^t)`` at the solution (smoothness included).
    max_violation : float
        Largest relative violation ``max(value / bound - 1, 0)`` over all constraints.
    converged : bool
        ``status == "converged"``.
    status : str
        ``"converged"``, ``"infeasible"`` (the bound cannot be met), ``"max_iterations"``,
        ``"unconstrained"`` (ibr) or ``"failed"`` (non-finite values).
    violations : dict[str, Tensor]
        Per-family relative violations (see :meth:`CouplingProblem.violation_report`).
    multipliers : Tensor (C,)
    penalty : float
    history : list[dict]
        One entry per outer iteration: objective, max_violation, penalty, inner iterations.
    iterations : int
        Outer iterations.
    inner_iterations : int
        Total inner (L-BFGS) iterations.
    evaluations : int
        Objective and gradient evaluations.
    seconds : float
        Wall time of the solve.
    """

    preferences: list[Preference]
    objective: float
    max_violation: float
    converged: bool
    status: str
    violations: dict[str, Tensor]
    multipliers: Tensor
    penalty: float
    history: list[dict] = field(default_factory=list)
    iterations: int = 0
    inner_iterations: int = 0
    evaluations: int = 0
    seconds: float = 0.0
    message: str = ""

    @property
    def robot(self) -> Preference:
        """The robot's planned preference (agent 0)."""
        return self.preferences[0]

    def __repr__(self) -> str:
        return (
            f"SolveResult(status={self.status!r}, objective={self.objective:.6g}, "
            f"max_violation={self.max_violation:.3g}, iterations={self.iterations}, "
            f"inner_iterations={self.inner_iterations}, seconds={self.seconds:.3g})"
        )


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


def _init_for(problem: CouplingProblem, warm: Sequence[Preference] | None) -> list[Preference]:
    """Initial preferences: the problem's, with free agents replaced by the warm start where
    it has the same representation (and, for weights-only particles, the same particles)."""
    init = list(problem.init)
    if warm is None:
        return init
    if len(warm) != problem.A:
        raise ValueError(f"warm_start must hold {problem.A} preferences, got {len(warm)}")
    for i in problem.free_agents:
        w, q = warm[i], init[i]
        if type(w) is not type(q) or (w.T, w.d) != (q.T, q.d):
            continue
        if isinstance(q, ParticlePreference):
            if problem.modes[i] == "weights":
                if w.N != q.N:
                    continue
                init[i] = q.with_weights(w.log_weights.to(q.dtype), normalize=True)
            else:
                init[i] = ParticlePreference(
                    w.particles, w.log_weights, q.bandwidth, validate=False
                )
        else:
            init[i] = w.to(dtype=q.dtype, device=q.device)
    return init


def _flat_violation(problem: CouplingProblem, g: Tensor) -> Tensor:
    """Relative violation from constraint values: log-overlap constraints ``exp(g) - 1``."""
    if g.numel() == 0:
        return g
    if problem.aggregate:
        return g.clamp_min(0.0)
    n_pair = len(problem.pairs) * problem.T
    pair = torch.expm1(g[:n_pair]).clamp_min(0.0)
    return torch.cat([pair, g[n_pair:].clamp_min(0.0)])


def _solve_al(
    problem: CouplingProblem,
    warm_start: Sequence[Preference] | SolveResult | None = None,
    tol: float = 1e-4,
    ftol: float = 1e-7,
    max_outer: int = 40,
    max_inner: int = 60,
    penalty: float = 1.0,
    penalty_growth: float = 10.0,
    max_penalty: float = 1e9,
    multipliers: Tensor | None = None,
    history_size: int = 20,
    progress: bool = False,
    gtol: float | None = None,
) -> SolveResult:
    t0 = time.perf_counter()
    if gtol is None:
        gtol = 1e-9 if problem.dtype == torch.float64 else 1e-6
    warm_prefs = warm_start.preferences if isinstance(warm_start, SolveResult) else warm_start
    if multipliers is None and isinstance(warm_start, SolveResult):
        multipliers = warm_start.multipliers
    prob = problem.with_init(_init_for(problem, warm_prefs)) if warm_prefs else problem
    _check_particle_feasibility(prob)
    x = prob.variables()
    with torch.no_grad():
        g0 = prob.evaluate(x).constraints
    C = g0.numel()
    lam = torch.zeros(C, dtype=prob.dtype, device=prob.device)
    if multipliers is not None and multipliers.numel() == C:
        lam = multipliers.detach().to(lam).clamp_min(0.0).clone()
    mu = float(penalty)
    history: list[dict] = []
    n_eval = 0
    inner_total = 0
    status, message = "max_iterations", ""
    prev_viol = math.inf
    prev_obj = math.inf
    state = None
    if not x:  # nothing free: evaluate only
        with torch.no_grad():
            state = prob.evaluate(x)
        viol = float(_flat_violation(prob, state.constraints).max()) if C else 0.0
        status = "converged" if viol <= tol else "infeasible"
        return _result(
            prob,
            state,
            lam,
            mu,
            history,
            0,
            0,
            0,
            t0,
            status,
            "no free agent; constraints evaluated only",
        )
    bar = _progress(progress, max_outer)
    for outer in range(max_outer):
        opt = torch.optim.LBFGS(
            x,
            lr=1.0,
            max_iter=max_inner,
            history_size=history_size,
            tolerance_grad=gtol,
            tolerance_change=1e-12 if prob.dtype == torch.float64 else 1e-8,
            line_search_fn="strong_wolfe",
        )

        def closure(opt=opt, lam=lam, mu=mu) -> Tensor:
            nonlocal n_eval
            n_eval += 1
            opt.zero_grad()
            st = prob.evaluate(x)
            if C:
                shifted = (lam + mu * st.constraints).clamp_min(0.0)
                loss = st.objective + (shifted.square() - lam.square()).sum() / (2.0 * mu)
            else:
                loss = st.objective
            if not torch.isfinite(loss):
                raise FloatingPointError("non-finite augmented Lagrangian")
            loss.backward()
            return loss

        try:
            opt.step(closure)
        except FloatingPointError as exc:
            status, message = "failed", str(exc)
            break
        inner = int(opt.state[opt._params[0]].get("n_iter", 0))
        inner_total += inner
        with torch.no_grad():
            state = prob.evaluate(x)
            g = state.constraints
            viol = float(_flat_violation(prob, g).max()) if C else 0.0
            obj = float(state.objective)
            if C:
                lam = (lam + mu * g).clamp_min(0.0)
        history.append(
            {
                "outer": outer,
                "objective": obj,
                "max_violation": viol,
                "penalty": mu,
                "inner_iterations": inner,
            }
        )
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=f"{obj:.4g}", violation=f"{viol:.2g}")
        settled = abs(obj - prev_obj) <= ftol * (1.0 + abs(obj)) or inner <= 1
        if viol <= tol and (settled or C == 0):
            status = "converged"
            break
        if C and viol > max(0.25 * prev_viol, 10.0 * tol):
            if mu >= max_penalty:
                status = "infeasible"
                message = (
                    f"constraints still violated by {viol:.3g} (relative) at the "
                    f"largest penalty {mu:.3g}: the safety bound cannot be met"
                )
                break
            mu = min(mu * penalty_growth, max_penalty)
        prev_viol, prev_obj = viol, obj
    if bar is not None:
        bar.close()
    if state is None:
        with torch.no_grad():
            state = prob.evaluate(x)
    return _result(
        prob, state, lam, mu, history, len(history), inner_total, n_eval, t0, status, message
    )


def _progress(enabled: bool, total: int):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="augmented Lagrangian", leave=False)


def _result(prob, state, lam, mu, history, outer, inner, n_eval, t0, status, message):
    prefs = [p.detach() for p in state.preferences]
    viol = prob.violation_report(prefs)
    # With the aggregated constraint the per-step overlaps and wall masses may exceed their
    # own bounds (only their weighted sum is constrained): report the constraint solved.
    fams = [viol["aggregate"]] if "aggregate" in viol else list(viol.values())
    maxv = max((float(v.max()) for v in fams if v.numel()), default=0.0)
    return SolveResult(
        preferences=prefs,
        objective=float(state.objective),
        max_violation=maxv,
        converged=status == "converged",
        status=status,
        violations=viol,
        multipliers=lam.detach(),
        penalty=mu,
        history=history,
        iterations=outer,
        inner_iterations=inner,
        evaluations=n_eval,
        seconds=time.perf_counter() - t0,
        message=message,
    )


def _check_particle_feasibility(prob: CouplingProblem) -> None:
    """Weights-only particles cannot beat the closest-pair bound: no reweighting brings
    ``<P_i, P_j>`` below ``min_{n,m} K(x_n, y_m)``. Raise a clear error when the bound lies
    below it at some step (the problem is infeasible as posed)."""
    from ergodic_dso.preferences import log_cross_kernel

    for i, j in prob.pairs:
        a, b = prob.init[i], prob.init[j]
        if not (isinstance(a, ParticlePreference) and isinstance(b, ParticlePreference)):
            continue
        if prob.modes[i] == "weights+positions" or prob.modes[j] == "weights+positions":
            continue
        extra = 0.0 if prob.collision_width is None else prob.collision_width**2
        with torch.no_grad():
            lk = log_cross_kernel(a.components(), b.components(), extra)
            best = lk.flatten(1).amin(-1)
            if prob.modes[i] == "fixed" and prob.modes[j] == "fixed":
                continue
            lb = prob._log_bounds[(i, j)]
            bad = best > lb
        if bool(bad.any()):
            t = int(torch.nonzero(bad)[0])
            raise ValueError(
                f"infeasible safety bound for agents ({i}, {j}) at step {t}: the smallest "
                f"achievable overlap of the fixed particles is {float(best[t].exp()):.3g} > "
                f"bound {float(lb[t].exp()):.3g}; raise the bound, sample more particles or "
                "let positions move"
            )


def _solve_ibr(
    problem: CouplingProblem,
    warm_start: Sequence[Preference] | SolveResult | None = None,
    n_iters: int = 20,
    beta: float = 1.0,
) -> SolveResult:
    """Multiplicative weights: ``log w_i = log wbar_i - beta sum_j (K_ij w_j) / b_ij``.

    Agents are updated in turn (Gauss-Seidel) from their reference weights ``wbar_i``. The
    kernel ``K_ij`` is the overlap kernel of the problem; dividing by the bound makes
    ``beta`` dimensionless. Walls and the bounds as constraints are ignored.
    """
    t0 = time.perf_counter()
    warm_prefs = warm_start.preferences if isinstance(warm_start, SolveResult) else warm_start
    prob = problem.with_init(_init_for(problem, warm_prefs)) if warm_prefs else problem
    for i in prob.free_agents:
        if not isinstance(prob.init[i], ParticlePreference) or prob.modes[i] != "weights":
            raise ValueError("ibr needs every free agent to be particles with mode 'weights'")
    from ergodic_dso.preferences import log_cross_kernel

    extra = 0.0 if prob.collision_width is None else prob.collision_width**2
    prefs = list(prob.init)
    K = {}
    with torch.no_grad():
        for i, j in prob.pairs:
            lk = log_cross_kernel(prefs[i].components(), prefs[j].components(), extra)
            K[(i, j)] = torch.exp(lk - prob._log_bounds[(i, j)][:, None, None])
        lw = {i: prefs[i].log_weights.clone() for i in range(prob.A)}
        ref = {i: prob.references[i].log_weights for i in prob.free_agents}
        for _ in range(n_iters):
            for i in prob.free_agents:
                cost = torch.zeros_like(lw[i])
                for j in range(prob.A):
                    if j == i:
                        continue
                    wj = lw[j].exp()
                    if (i, j) in K:
                        cost = cost + (K[(i, j)] @ wj.unsqueeze(-1)).squeeze(-1)
                    else:
                        cost = cost + (K[(j, i)].transpose(-1, -2) @ wj.unsqueeze(-1)).squeeze(-1)
                new = ref[i] - beta * cost
                lw[i] = new - torch.logsumexp(new, -1, keepdim=True)
        out = [prefs[i].with_weights(lw[i]) if i in ref else prefs[i] for i in range(prob.A)]
        state = prob.evaluate(prob.variables(out))
    res = _result(
        prob,
        state,
        torch.zeros(0, dtype=prob.dtype),
        0.0,
        [],
        n_iters,
        0,
        n_iters,
        t0,
        "unconstrained",
        "iterative best response: constraints not enforced",
    )
    return res


SOLVERS = {"al": _solve_al, "ibr": _solve_ibr}


def solve(problem: CouplingProblem, method: str = "al", **options) -> SolveResult:
    """Solve a coupling problem.

    Parameters
    ----------
    problem : CouplingProblem
    method : {"al", "ibr"}
        Augmented Lagrangian (default) or iterative best response (particles only).
    **options
        ``"al"``: ``warm_start`` (a :class:`SolveResult` or preferences; multipliers are
        reused from a result), ``tol`` (relative violation, default ``1e-4``), ``ftol``,
        ``max_outer``, ``max_inner``, ``penalty``, ``penalty_growth``, ``max_penalty``,
        ``multipliers``, ``history_size``, ``progress``, ``gtol`` (the inner L-BFGS
        gradient tolerance). Every method: ``threads`` (intra-op CPU threads during the
        solve, default 1; ``None`` leaves torch's setting). ``"ibr"``: ``warm_start``,
        ``n_iters``, ``beta``.

    Returns
    -------
    SolveResult

    Raises
    ------
    ValueError
        Unknown method or options, or a safety bound that fixed particles cannot meet.
    """
    if not isinstance(problem, CouplingProblem):
        raise ValueError(f"problem must be a CouplingProblem, got {type(problem).__name__}")
    if method not in SOLVERS:
        raise ValueError(f"method must be one of {sorted(SOLVERS)}, got {method!r}")
    # Weights that drift below exp(-708) become subnormal floats, whose arithmetic is
    # 10-20x slower on x86; flush them to zero during the solve (restored afterwards).
    flushed = torch.set_flush_denormal(True)
    # Planning problems are many small tensor operations: extra intra-op threads only add
    # synchronisation (a small batched Cholesky is ~1000x slower with 2 threads on a busy
    # machine), so the solve runs single-threaded on the CPU unless told otherwise.
    threads = options.pop("threads", 1)
    saved = torch.get_num_threads()
    if threads is not None and problem.device.type == "cpu":
        torch.set_num_threads(int(threads))
    try:
        return SOLVERS[method](problem, **options)
    except TypeError as exc:
        if "unexpected keyword" in str(exc):
            raise ValueError(f"solve(method={method!r}): {exc}") from exc
        raise
    finally:
        torch.set_num_threads(saved)
        if flushed:
            torch.set_flush_denormal(False)
