"""``solve(problem, method="al")``: the augmented Lagrangian, for every problem.

Powell-Hestenes-Rockafellar form for inequalities ``g(x) <= 0``:

.. math:: L_\\mu(x, \\lambda) = f(x) + \\frac{1}{2\\mu} \\sum_c
          \\left(\\max(0, \\lambda_c + \\mu g_c(x))^2 - \\lambda_c^2\\right)

minimised over ``x`` by a quasi-Newton method with a strong Wolfe line search
(deterministic, :mod:`ergodic_dso.solvers.quasi_newton`), then ``lambda <- max(0, lambda +
mu g(x))``; the penalty ``mu`` grows by ``penalty_growth`` whenever the violation has not
fallen to a quarter of the previous one. Stops when the relative violation of every
constraint is at most ``tol`` and the objective has settled. Reports ``"infeasible"`` when
the penalty reaches ``max_penalty`` with the constraints still violated. The quasi-Newton
model: when ``L_mu`` is a sum of per-step terms (per-step constraints, no smoothness term;
every Gaussian problem of the strategies) one dense BFGS matrix per time step
(:class:`~ergodic_dso.solvers.quasi_newton.BlockBFGS`, the partitioned quasi-Newton method of
Griewank & Toint), otherwise L-BFGS (:class:`~ergodic_dso.solvers.quasi_newton.LBFGSMemory`,
the iteration of ``torch.optim.LBFGS``); either keeps its curvature from one outer iteration
to the next while the penalty stays. The gradient is the problem's vector-Jacobian product
(:meth:`CouplingProblem.evaluate_vjp`). Where the problem has an array path
(:meth:`CouplingProblem.array_path`: the fused 2-D Gaussian sweeps, float64 on the CPU) the
same iteration runs on NumPy vectors (:data:`ARRAY_PATH`): no tensor per evaluation, the
same decisions, other roundings (its inner products summed in index order, the same on
every CPU); there, with the L-BFGS model and no time limit, each inner solve is one
compiled loop (:data:`COMPILED_INNER`, :mod:`~ergodic_dso.solvers._al_numba`) that takes
the Python loop's steps to the bit.

Reference: Nocedal & Wright, *Numerical Optimization*, 2nd ed., section 17.4 (PHR augmented
Lagrangian).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ergodic_dso._compat import optional_module
from ergodic_dso._validation import (
    check_options,
    int_option,
    optional,
    real_option,
)
from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.components import log_cross_kernel
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.problem import compile_kernels as compile_evaluation
from ergodic_dso.problem._fused2 import ArrayEvaluation, warm_problem
from ergodic_dso.problem.coupling import CouplingProblem, ProblemState
from ergodic_dso.solvers.quasi_newton import (
    BlockBFGS,
    InnerResult,
    LBFGSMemory,
    array_dot,
    eval_budget,
    lbfgs,
    max_abs,
)
from ergodic_dso.solvers.result import SolveResult, Status, result_from_state
from ergodic_dso.solvers.warm import WarmStart, init_for, select_warm

if TYPE_CHECKING:
    from ergodic_dso.problem._fused2 import FusedConstants, FusedGaussian2

__all__ = ["compile_kernels", "solve_al", "step_blocks"]


#: Use the per-step block BFGS model (:class:`~ergodic_dso.solvers.quasi_newton.BlockBFGS`)
#: for step-separable problems.
BLOCK_QUASI_NEWTON = True
#: The penalty grows while the violation exceeds this many times ``tol`` and did not fall
#: to a quarter of the previous one (a violation stalled between ``tol`` and this many times
#: ``tol`` never raises it; 1 fixes such stalls in the closed loop but not every test).
PENALTY_FLOOR = 10.0
#: Also raise the penalty when the inner solve stalls (at most one step) with the violation
#: between ``tol`` and ``PENALTY_FLOOR tol`` (see :func:`solve_al`).
STALL_PENALTY = True
#: Iterate on NumPy vectors where the problem has an array path
#: (:meth:`~ergodic_dso.problem.coupling.CouplingProblem.array_path`: the fused 2-D Gaussian
#: sweeps, float64 on the CPU); otherwise, and with ``False``, on tensors.
ARRAY_PATH = True
#: Restart from steepest descent when a quasi-Newton step fails (the ``restart`` option of
#: :func:`~ergodic_dso.solvers.quasi_newton.lbfgs`).
RESTART = True
#: On the array path with the L-BFGS model and no time limit, run each inner solve as one
#: compiled loop (:mod:`~ergodic_dso.solvers._al_numba`, where numba is installed): the same
#: iterates to the bit as :func:`~ergodic_dso.solvers.quasi_newton.lbfgs` in Python.
COMPILED_INNER = True
#: Stop on the KKT conditions as well as on the settled objective (see :func:`solve_al`).
KKT_STOP = True
#: On a penalty increase, forget the per-step curvature only where a constraint is active.
PARTIAL_RESET = True
#: Largest block (variables per time step) for
#: :class:`~ergodic_dso.solvers.quasi_newton.BlockBFGS`; L-BFGS beyond.
MAX_BLOCK = 64


#: The checks of the scalar options of :func:`solve_al` (``ValueError`` for a bad value,
#: ``TypeError`` for a wrong type, each naming the option).
OPTION_CHECKS = {
    "tol": real_option(low=0.0),
    "ftol": real_option(low=0.0),
    "gtol": optional(real_option(low=0.0)),
    "max_outer": int_option(0),
    "max_inner": int_option(0),
    "penalty": real_option(low=0.0, low_open=True),
    "penalty_growth": real_option(low=1.0, low_open=True),
    "max_penalty": real_option(low=0.0, low_open=True, allow_inf=True),
    "history_size": int_option(1),
    "time_limit": optional(real_option(low=0.0, allow_inf=True)),
    "max_evaluations": optional(int_option(1)),
}


def step_blocks(prob: CouplingProblem, shapes: Sequence[torch.Size]) -> Tensor | None:
    """Flat indices ``(T, B)`` of each time step's variables when the augmented Lagrangian
    is a sum of per-step terms (per-step constraints, no smoothness term), else ``None``.

    Every variable's first axis is time (:meth:`CouplingProblem.variables`); block ``t``
    gathers ``v[t]`` of every variable ``v``.
    """
    if prob.aggregate or prob.smoothness > 0 or prob.motion is not None or not shapes:
        # (a motion couples each step to its neighbours: measured, the per-step blocks then
        # take more iterations than L-BFGS)
        return None
    T = prob.T
    if any(sh[0] != T for sh in shapes):
        return None
    rows, off = [], 0
    for sh in shapes:
        k = math.prod(sh[1:])
        rows.append(off + torch.arange(T)[:, None] * k + torch.arange(k)[None, :])
        off += T * k
    index = torch.cat(rows, 1)
    if index.shape[1] > MAX_BLOCK:
        return None
    return index.to(prob.device)


class _Settings(NamedTuple):
    """The stopping rules and penalty schedule of one solve (see :func:`solve_al`)."""

    tol: float  # largest relative violation accepted
    ftol: float  # settled objective, complementarity gap (relative to 1 + |f|)
    gtol: float  # inner gradient tolerance (max-norm)
    tol_change: float  # inner step and objective changes below this end an inner solve
    max_outer: int  # outer iterations
    max_inner: int  # inner iterations per outer one
    penalty_growth: float  # factor of a penalty increase
    max_penalty: float  # the penalty beyond which the problem is declared infeasible
    time_limit: float | None  # the real-time budget in seconds (None: none)
    deadline: float  # its end, a time.perf_counter() reading (inf: none)
    max_evaluations: int | None  # the evaluation budget (None: none)


class _Lagrangian:
    """The augmented Lagrangian of a problem at the penalty ``mu`` and the multipliers
    ``lam``, as a function of the flat variables (the ``fg`` of
    :func:`~ergodic_dso.solvers.quasi_newton.lbfgs`):

    ``L = f + (sum_c max(0, lam_c + mu g_c)^2 - |lam|^2) / (2 mu)``, whose gradient is the
    vector-Jacobian product of ``(f, g)`` with weights ``(1, max(0, lam + mu g))``.
    """

    def __init__(self, prob: CouplingProblem, mu: float) -> None:
        self.prob = prob
        # the multipliers
        self.mu = mu  # the penalty
        self.start: Tensor | None = None  # (C,) starting multipliers (None: zeros)
        self.lam: Tensor | None = None  # (C,) the multipliers, set at the first evaluation
        self.lam_sq = 0.0  # |lam|^2
        # counters
        self.evaluations = 0

    def __call__(self, z: Tensor) -> tuple[float, Tensor, ProblemState]:
        """Augmented Lagrangian, its gradient and the problem state at ``z``."""
        prob = self.prob
        self.evaluations += 1
        st, vjp = prob.evaluate_vjp(z)
        g_c = st.constraints.detach()
        if self.lam is None:  # first evaluation: the constraint count is known now
            lam = torch.zeros(g_c.numel(), dtype=prob.dtype, device=prob.device)
            start = self.start
            if start is not None and start.numel() == g_c.numel():
                lam = start.detach().to(lam).clamp_min(0.0).clone()
            self.lam = lam
            self.lam_sq = float(lam.square().sum())
        f = float(st.objective.detach())
        if g_c.numel():
            shifted = (self.lam + self.mu * g_c).clamp_min(0.0)
            f += (float(shifted.square().sum()) - self.lam_sq) / (2.0 * self.mu)
        else:
            shifted = g_c
        if not math.isfinite(f):
            # a trial step too far (an overflowing spread): the line search backs off
            return math.inf, torch.full_like(z, math.nan), st
        return f, vjp(1.0, shifted), st

    def update(self, g: Tensor) -> None:
        """The multiplier step ``lam <- max(0, lam + mu g)`` at the constraint values ``g``."""
        self.lam = (self.lam + self.mu * g).clamp_min(0.0)
        self.lam_sq = float(self.lam.square().sum())

    def gap(self, g: Tensor) -> float:
        """The complementarity gap ``|lam^T g| = |f - L(x, lam)|`` at the constraint values
        ``g``, in objective units."""
        return float((self.lam * g).sum().abs())


class _ArrayLagrangian(_Lagrangian):
    """:class:`_Lagrangian` on NumPy float64 vectors, for a problem with an
    :meth:`~ergodic_dso.problem.coupling.CouplingProblem.array_path`: the same function
    and gradient, the evaluation and the multipliers kept in NumPy (no tensor per
    evaluation; the states it returns hold tensors, their preferences built when read).
    :attr:`lam` is a tensor view of the NumPy multipliers."""

    def __init__(self, prob: CouplingProblem, fast: FusedGaussian2, mu: float) -> None:
        super().__init__(prob, mu)
        self.fast = fast
        self._constants: FusedConstants | None = None  # this solve's, at the first inner solve
        self._lam: np.ndarray | None = None

    @property  # type: ignore[override]
    def lam(self) -> Tensor | None:
        return None if self._lam is None else torch.from_numpy(self._lam)

    @lam.setter
    def lam(self, value: Tensor | None) -> None:
        self._lam = None if value is None else value.detach().cpu().double().numpy().copy()

    def init_multipliers(self, C: int) -> None:
        """Set the ``C`` multipliers (from :attr:`start` where it has ``C``, else zeros) if
        they are not set yet."""
        if self._lam is not None:
            return
        lam = np.zeros(C)
        start = self.start
        if start is not None and start.numel() == C:
            lam = np.maximum(start.detach().cpu().double().numpy(), 0.0)
        self._lam = lam
        self.lam_sq = array_dot(lam, lam)

    def __call__(self, z: np.ndarray) -> tuple[float, np.ndarray, ProblemState]:
        """Augmented Lagrangian, its gradient and the problem state at ``z``."""
        self.evaluations += 1
        e = self.fast.evaluate_array(z)
        g_c = e.constraints
        self.init_multipliers(g_c.size)
        f = e.objective
        state = self.fast.state(z, e)
        if g_c.size:
            shifted = np.maximum(self._lam + self.mu * g_c, 0.0)
            f += (array_dot(shifted, shifted) - self.lam_sq) / (2.0 * self.mu)
        else:
            shifted = g_c
        if not math.isfinite(f):
            return math.inf, np.full_like(z, math.nan), state
        return f, e.backward(1.0, shifted), state

    def update(self, g: Tensor) -> None:
        """The multiplier step ``lam <- max(0, lam + mu g)`` at the constraint values ``g``."""
        self._lam = np.maximum(self._lam + self.mu * g.detach().numpy(), 0.0)
        self.lam_sq = array_dot(self._lam, self._lam)

    def gap(self, g: Tensor) -> float:
        """:meth:`_Lagrangian.gap`, summed in index order as every inner product here."""
        return abs(array_dot(self._lam, g.detach().numpy()))


@dataclass
class _Outer:
    """The state of the outer iteration."""

    # the iterate
    x: Tensor | np.ndarray  # (n,) flat variables (NumPy on the array path)
    state: ProblemState | None = None  # the problem at x; None before the first inner solve
    # the previous outer iteration
    prev_viol: float = math.inf  # its largest relative violation
    prev_obj: float = math.inf  # its objective
    # the record
    inner_total: int = 0  # inner iterations so far
    best: tuple | None = None  # (infeasible?, objective or violation, state): best end point
    history: list[dict] = field(default_factory=list)  # one entry per outer iteration
    status: Status = Status.MAX_ITERATIONS
    message: str = ""


def solve_al(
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
    time_limit: float | None = None,
    curvature: Tensor | None = None,
    candidates: Sequence[WarmStart] | None = None,
    max_evaluations: int | None = None,
) -> SolveResult:
    """The PHR augmented Lagrangian (see the module docstring).

    Stopping (Birgin & Martinez, *Practical Augmented Lagrangian Methods for Constrained
    Optimization*, SIAM 2014, chapter 4): after the inner solve of an outer iteration and the
    multiplier update ``lam+ = max(0, lam + mu g(x))``, the inner gradient is the gradient of
    the Lagrangian at the new multipliers,

    .. math:: \\nabla_x L_\\mu(x, \\lambda) = \\nabla f(x) + J(x)^T \\lambda^+ .

    The solve has converged when the relative violation is at most ``tol`` and either the
    KKT conditions hold to the tolerances (stationarity: the inner solve reached
    ``|grad L|_inf <= gtol``; complementarity: the gap ``|lam+^T g(x)| = |f(x) - L(x,
    lam+)|`` between the objective and the Lagrangian, which bounds how far the objective
    can still move, is at most ``ftol (1 + |f|)``), or the objective has settled, ``|f_k -
    f_{k-1}| <= ftol (1 + |f_k|)`` (or the inner solve made at most one step).

    ``time_limit`` (seconds of wall time; ``None``: none) is a real-time budget: the inner
    solve stops after the iteration that passes it and the solve returns with status
    ``"time_limit"`` (not converged) at the best iterate met at the end of an inner solve:
    the feasible one (relative violation at most ``tol``) of least objective, else the
    least violating one. Its multipliers are the latest ones (for the next warm start).
    ``max_evaluations`` (``None``: none) is the same budget counted in evaluations of the
    augmented Lagrangian (those of ``candidates`` included), so that where it stops does
    not depend on the machine's speed: no inner solve goes past it, and a solve that
    spends it before converging returns the best iterate so far with status
    ``"max_iterations"``.

    The inner minimiser (:func:`~ergodic_dso.solvers.quasi_newton.lbfgs`) is a quasi-Newton
    iteration with a strong Wolfe line search on the flattened variables, its model per-step
    BFGS blocks (:class:`~ergodic_dso.solvers.quasi_newton.BlockBFGS`) for step-separable
    problems and L-BFGS (``history_size`` pairs) otherwise. The model is kept from one outer
    iteration to the next while the penalty stays the same (the subproblems differ only in
    the multipliers there), and dropped when the penalty grows. The evaluation at the point
    an inner solve stops gives the constraint values of the multiplier update (no separate
    evaluation).
    """
    t0 = time.perf_counter()
    check_options(OPTION_CHECKS, dict(
        tol=tol, ftol=ftol, gtol=gtol, max_outer=max_outer, max_inner=max_inner,
        penalty=penalty, penalty_growth=penalty_growth, max_penalty=max_penalty,
        history_size=history_size, time_limit=time_limit, max_evaluations=max_evaluations,
    ))  # fmt: skip
    if gtol is None:
        gtol = 1e-9 if problem.dtype == torch.float64 else 1e-6
    if candidates:
        if warm_start is not None or multipliers is not None or curvature is not None:
            raise ValueError("give either candidates or warm_start/multipliers/curvature")
        warm_start = candidates[0].preferences
    warm_prefs = warm_start.preferences if isinstance(warm_start, SolveResult) else warm_start
    if multipliers is None and isinstance(warm_start, SolveResult):
        multipliers = warm_start.multipliers
    prob = problem.with_init(init_for(problem, warm_prefs)) if warm_prefs else problem
    _check_particle_feasibility(prob)
    x0 = prob.variables()
    mu = float(penalty)
    if not x0:  # nothing free: evaluate only
        return _evaluate_only(prob, x0, tol, mu, t0)
    shapes = [v.shape for v in x0]
    sizes = [v.numel() for v in x0]
    x = torch.cat([v.detach().reshape(-1) for v in x0])
    settings = _Settings(
        tol=tol,
        ftol=ftol,
        gtol=gtol,
        tol_change=1e-12 if prob.dtype == torch.float64 else 1e-8,
        max_outer=max_outer,
        max_inner=max_inner,
        penalty_growth=penalty_growth,
        max_penalty=max_penalty,
        time_limit=time_limit,
        deadline=math.inf if time_limit is None else t0 + float(time_limit),
        max_evaluations=max_evaluations,
    )
    fast = prob.array_path() if ARRAY_PATH else None
    fg = _Lagrangian(prob, mu) if fast is None else _ArrayLagrangian(prob, fast, mu)
    blocks = step_blocks(prob, shapes) if BLOCK_QUASI_NEWTON else None
    memory = BlockBFGS(blocks) if blocks is not None else LBFGSMemory(history_size)
    if candidates:
        # per step only where the steps are independent (a motion's steps are coupled)
        sel_blocks = blocks if prob.motion is None else None
        x, multipliers, curvature, used = select_warm(prob, candidates, sel_blocks, mu)
        fg.evaluations += used
    fg.start = multipliers
    if fast is not None:  # the iteration on NumPy vectors (the tensor x is not touched)
        x = x.detach().numpy().copy()
    if curvature is not None and blocks is not None:
        memory.warm(curvature)
    bar = _progress(progress, max_outer)
    outer = _Outer(x)
    _iterate(prob, fg, memory, outer, settings, bar)
    if bar is not None:
        bar.close()
    if isinstance(outer.x, np.ndarray):
        outer.x = torch.from_numpy(outer.x)
    state = outer.state
    if state is None:
        with torch.no_grad():
            variables = [p.view(s) for p, s in zip(outer.x.split(sizes), shapes, strict=True)]
            state = prob.evaluate(variables)
    lam = fg.lam
    if lam is None:
        lam = torch.zeros(state.constraints.numel(), dtype=prob.dtype, device=prob.device)
    out = result_from_state(
        prob,
        state,
        lam,
        status=outer.status,
        started=t0,
        penalty=fg.mu,
        history=outer.history,
        iterations=len(outer.history),
        inner_iterations=outer.inner_total,
        evaluations=fg.evaluations,
        message=outer.message,
    )
    if isinstance(memory, BlockBFGS) and memory.H is not None:
        H = memory.H
        out.curvature = torch.from_numpy(H.copy()) if isinstance(H, np.ndarray) else H.clone()
    return out


def _iterate(
    prob: CouplingProblem,
    fg: _Lagrangian,
    memory: BlockBFGS | LBFGSMemory,
    it: _Outer,
    cfg: _Settings,
    bar,
) -> None:
    """The outer iterations from ``it``: an inner solve, the multiplier step, the stopping
    rules (see :func:`solve_al`) and the penalty schedule; ``it`` holds where they end."""
    tol, ftol = cfg.tol, cfg.ftol
    budget = cfg.max_evaluations
    for outer in range(cfg.max_outer):
        if budget is not None and fg.evaluations >= budget:
            _stop_at_best(it, f"evaluation budget of {budget} spent after {outer} outer "
                              "iterations")
            break
        K = _inner_kernels(fg, memory, cfg)
        if K is None:
            f, grad, aux = fg(it.x)
            res = lbfgs(
                fg, it.x, f, grad, aux, memory, cfg.max_inner, cfg.gtol, cfg.tol_change,
                cfg.deadline, restart=RESTART,
                max_eval=None if budget is None else budget - fg.evaluations + 1,
            )  # fmt: skip
        else:
            res = _inner_compiled(K, fg, memory, it.x, cfg, budget)
        if not math.isfinite(res.f):
            it.status, it.message = Status.FAILED, "non-finite augmented Lagrangian"
            break
        it.x, it.state = res.x, res.aux
        state = res.aux
        inner = res.iterations
        it.inner_total += inner
        stationary = max_abs(res.g) <= cfg.gtol
        mu = fg.mu
        with torch.no_grad():
            g = state.constraints.detach()
            C = g.numel()
            viol = _violation(prob, g)
            obj = float(state.objective)
            comp = 0.0
            if C:
                fg.update(g)
                comp = fg.gap(g)  # |lam+^T g| = |f - L(x, lam+)|
        key = (viol > tol, obj if viol <= tol else viol)
        if it.best is None or key < it.best[:2]:
            it.best = (*key, state)
        it.history.append(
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
        # (an inner solve cut short by the evaluation budget has not settled)
        cut = budget is not None and fg.evaluations >= budget
        settled = abs(obj - it.prev_obj) <= ftol * (1.0 + abs(obj)) or (inner <= 1 and not cut)
        kkt = KKT_STOP and stationary and comp <= ftol * (1.0 + abs(obj))
        if viol <= tol and (settled or kkt or C == 0):
            it.status = Status.CONVERGED
            break
        if time.perf_counter() > cfg.deadline:
            _stop_at_best(it, f"time limit of {cfg.time_limit:.3g} s reached after "
                              f"{outer + 1} outer iterations", Status.TIME_LIMIT)
            break
        # the penalty grows while the violation stays well above tol, and also when it is
        # between tol and PENALTY_FLOOR tol but the inner solve no longer moves (at most one
        # step, the violation down by less than half): the multiplier steps mu g are then
        # too small to make progress at this penalty
        stalled = STALL_PENALTY and inner <= 1 and viol > tol and viol > 0.5 * it.prev_viol
        if C and (viol > max(0.25 * it.prev_viol, PENALTY_FLOOR * tol) or stalled):
            if mu >= cfg.max_penalty:
                it.status = Status.INFEASIBLE
                it.message = (
                    f"constraints still violated by {viol:.3g} (relative) at the "
                    f"largest penalty {mu:.3g}: the safety bound cannot be met from this "
                    "start (no feasible point was found near it; another start or a looser "
                    "bound may have one)"
                )
                break
            fg.mu = mu = min(mu * cfg.penalty_growth, cfg.max_penalty)
            if isinstance(memory, BlockBFGS) and not prob.aggregate and PARTIAL_RESET:
                # another penalty: another curvature, but only in the steps where a
                # constraint enters the penalty (lam_c + mu g_c > 0 for the new lam, mu)
                active = ((fg.lam + mu * g) > 0).reshape(-1, prob.T).any(0)
                memory.reset(active)
            else:
                memory.reset()  # another penalty: another curvature
        it.prev_viol, it.prev_obj = viol, obj


def compile_kernels() -> float:
    """Compile the fused evaluation's kernels and the compiled inner solve's
    (:mod:`~ergodic_dso.solvers._al_numba`) now, or load them from numba's cache, so that
    no planning call pays it (about half a minute on a fresh install, well under a second
    after); returns the seconds it took (0 without numba)."""
    seconds = compile_evaluation()
    if optional_module("ergodic_dso.solvers._al_numba") is None:
        return seconds
    t0 = time.perf_counter()
    solve_al(warm_problem(), max_outer=1, max_inner=2)
    # the Python L-BFGS's first step (a time limit keeps the Python loop) sums |g| there
    optional_module("ergodic_dso.solvers._lbfgs_numba").asum(np.zeros(1))
    return seconds + time.perf_counter() - t0


def _inner_kernels(fg: _Lagrangian, memory: BlockBFGS | LBFGSMemory, cfg: _Settings):
    """The compiled inner solve's kernels (:mod:`~ergodic_dso.solvers._al_numba`) where
    they apply (the array path, the L-BFGS model, restarts, no deadline), else ``None``."""
    if not (COMPILED_INNER and RESTART and isinstance(fg, _ArrayLagrangian)
            and isinstance(memory, LBFGSMemory) and not math.isfinite(cfg.deadline)):
        return None
    return optional_module("ergodic_dso.solvers._al_numba")


def _inner_compiled(K, fg: _ArrayLagrangian, memory: LBFGSMemory, x: np.ndarray,
                    cfg: _Settings, budget: int | None) -> InnerResult:
    """The evaluation at ``x`` and the inner solve from it (:func:`lbfgs` with the same
    arguments as :func:`_iterate` gives it), in the compiled loop; ``fg`` counts the
    evaluations and ``memory`` holds the pairs afterwards, as after :func:`lbfgs`."""
    fast = fg.fast
    if fg._constants is None:
        fg._constants = fast.own_constants()
    C = fg._constants
    fg.init_multipliers(fast.rows)
    lam, lam_sq, mu = fg._lam, fg.lam_sq, float(fg.mu)
    fg.evaluations += 1
    f, g, aux = K.evaluate(x, C, lam, lam_sq, mu)
    # lbfgs's budget: max_eval evaluations, counting the one at x
    max_eval, hard = eval_budget(
        cfg.max_inner, None if budget is None else budget - fg.evaluations + 1)
    memory.array_buffers(x.size)
    mem = np.array([memory.k, memory.start, memory.gamma], dtype=np.float64)
    x, f, g, aux, iters, evals = K.inner_solve(
        C, lam, lam_sq, mu, x, f, g, aux, memory.V, memory.rho, memory._alpha, mem,
        cfg.max_inner, cfg.gtol, cfg.tol_change, max_eval, hard,
    )  # fmt: skip
    memory.k, memory.start, memory.gamma = int(mem[0]), int(mem[1]), float(mem[2])
    fg.evaluations += evals
    obj, g_c, l0, l1, l2 = aux
    state = fast.state(x, ArrayEvaluation(obj, g_c, _no_backward, (l0, l1, l2)))
    return InnerResult(x, f, g, state, iters, evals)


def _no_backward(w_obj: float, wc: np.ndarray) -> np.ndarray:
    """The ``backward`` of an evaluation made inside the compiled inner solve, whose work
    arrays stayed there: its state needs none (the gradient at that point is the inner
    solve's ``g``)."""
    raise RuntimeError("this evaluation was made inside the compiled inner solve and keeps "
                       "no vector-Jacobian product; evaluate the problem again for one")


def _stop_at_best(it: _Outer, why: str, status: Status = Status.MAX_ITERATIONS) -> None:
    """End the solve at the best iterate of the inner solves so far (the feasible one of
    least objective, else the least violating one), with ``status`` and a message that says
    ``why``; the starting point if no inner solve ended yet."""
    it.status = status
    if it.best is None:
        it.message = f"{why}; the starting point"
        return
    it.state = it.best[2]
    it.message = f"{why}; " + (
        f"no feasible iterate, the least violating one ({it.best[1]:.3g})"
        if it.best[0] else "the best feasible iterate")


def _violation(prob: CouplingProblem, g: Tensor) -> float:
    """The largest relative violation at the constraint values ``g (C,)`` (0 without any),
    in float64 and capped at the largest float: ``exp(g) - 1`` of a log-ratio overflows
    float32 beyond ``g = 88`` (a bound of ``1e-100`` against an overlap of ``1e-62``) and
    float64 beyond 709, and an infinite violation would compare equal to the last one and
    stop the penalty from growing."""
    if not g.numel():
        return 0.0
    v = float(prob.relative_violation(g.double()).max())
    return min(v, sys.float_info.max) if not math.isnan(v) else v


def _evaluate_only(
    prob: CouplingProblem, x0: list[Tensor], tol: float, mu: float, t0: float
) -> SolveResult:
    """Nothing free (``x0`` empty): the constraints at the problem's init."""
    with torch.no_grad():
        state = prob.evaluate(x0)
    C = state.constraints.numel()
    lam = torch.zeros(C, dtype=prob.dtype, device=prob.device)
    viol = float(prob.relative_violation(state.constraints).max()) if C else 0.0
    return result_from_state(
        prob,
        state,
        lam,
        status=Status.CONVERGED if viol <= tol else Status.INFEASIBLE,
        started=t0,
        penalty=mu,
        message="no free agent; constraints evaluated only",
    )


def _progress(enabled: bool, total: int):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="augmented Lagrangian", leave=False)


def _check_particle_feasibility(prob: CouplingProblem) -> None:
    """Weights-only particles cannot beat the closest-pair bound: no reweighting brings
    ``<P_i, P_j>`` below ``min_{n,m} K(x_n, y_m)``. Raise a clear error when the bound lies
    below it at some step, or, with the aggregated constraint, when these smallest overlaps
    alone exceed its budget, ``log sum_{t,i<j} exp(log min K - log b) > log budget`` (the
    problem is infeasible as posed)."""
    least: list[Tensor] = []  # log(min K / b) per constrained pair, (T,) each
    for i, j in prob.pairs:
        a, b = prob.init[i], prob.init[j]
        if not (isinstance(a, ParticlePreference) and isinstance(b, ParticlePreference)):
            continue
        if prob.modes[i] == "weights+positions" or prob.modes[j] == "weights+positions":
            continue
        if prob.modes[i] == "fixed" and prob.modes[j] == "fixed":
            continue
        extra = 0.0 if prob.collision_width is None else prob.collision_width**2
        with torch.no_grad():
            lk = log_cross_kernel(a.components(), b.components(), extra)
            best = lk.flatten(1).amin(-1)
            lb = prob.log_bounds[(i, j)]
            bad = best > lb
        least.append(best - lb)
        if prob.aggregate:
            continue
        if bool(bad.any()):
            t = int(torch.nonzero(bad)[0])
            raise ValueError(
                f"infeasible safety bound for agents ({i}, {j}) at step {t}: the smallest "
                f"achievable overlap of the fixed particles is {float(best[t].exp()):.3g} > "
                f"bound {float(lb[t].exp()):.3g}; raise the bound, sample more particles or "
                "let positions move"
            )
    if prob.aggregate and least:
        budget = float(prob.T if prob.budget is None else prob.budget)
        total = float(torch.logsumexp(torch.cat(least).double(), 0))
        if total > math.log(budget):
            raise ValueError(
                "infeasible aggregated safety bound: the smallest achievable overlaps of the "
                f"fixed particles alone sum to exp({total:.4g}) times their bounds, above the "
                f"budget {budget:g}; raise the bound or the budget, sample more particles or "
                "let positions move"
            )


# The names this module had before the quasi-Newton iteration and the warm starts moved to
# modules of their own, for one release.
_BlockBFGS = BlockBFGS
_LBFGSMemory = LBFGSMemory
_lbfgs = lbfgs
_init_for = init_for
_select_warm = select_warm
_step_blocks = step_blocks
_solve_al = solve_al

_FRONT = ("SOLVERS", "solve")
_WARM = (
    "WarmStart",
    "receding_candidates",
    "shift_curvature",
    "shift_multipliers",
    "shift_preference",
)


def __getattr__(name: str):
    """``solve``, ``SOLVERS``, ``SolveResult`` and the warm-start helpers, reachable here as
    they were (they live in :mod:`ergodic_dso.solvers`)."""
    if name in _FRONT:
        from ergodic_dso.solvers import _front

        return getattr(_front, name)
    if name in _WARM:
        from ergodic_dso.solvers import warm

        return getattr(warm, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
