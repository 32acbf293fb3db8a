"""Solvers for :class:`~ergodic_dso.CouplingProblem`.

``solve(problem, method="al")`` is the front door; it returns a :class:`SolveResult`.

* ``"al"``: augmented Lagrangian, Powell-Hestenes-Rockafellar form for inequalities
  ``g(x) <= 0``:

  .. math:: L_\\mu(x, \\lambda) = f(x) + \\frac{1}{2\\mu} \\sum_c
            \\left(\\max(0, \\lambda_c + \\mu g_c(x))^2 - \\lambda_c^2\\right)

  minimised over ``x`` by a quasi-Newton method with a strong Wolfe line search
  (deterministic), then ``lambda <- max(0, lambda + mu g(x))``; the penalty ``mu`` grows by
  ``penalty_growth`` whenever the violation has not fallen to a quarter of the previous one.
  Stops when the relative violation of every constraint is at most ``tol`` and the objective
  has settled. Reports ``"infeasible"`` when the penalty reaches ``max_penalty`` with the
  constraints still violated. The quasi-Newton model: when ``L_mu`` is a sum of per-step
  terms (per-step constraints, no smoothness term; every Gaussian problem of the
  strategies) one dense BFGS matrix per time step (:class:`_BlockBFGS`, the partitioned
  quasi-Newton method of Griewank & Toint), otherwise L-BFGS (:class:`_LBFGSMemory`, the
  iteration of ``torch.optim.LBFGS``); either keeps its curvature from one outer iteration
  to the next while the penalty stays. The gradient is the problem's vector-Jacobian
  product (:meth:`CouplingProblem.evaluate_vjp`).
* ``"ibr"``: the iterative best response of earlier sample-based work (DistNav):
  multiplicative weight updates ``w_i <- wbar_i exp(-beta sum_j K_ij w_j / b_ij)``,
  normalised, agent by agent, with no constraint. A baseline on particle problems.

References: Nocedal & Wright, *Numerical Optimization*, 2nd ed., section 17.4 (PHR
augmented Lagrangian), section 7.2 (L-BFGS; the compact form: Byrd, Nocedal & Schnabel,
Math. Programming 63, 1994) and section 7.4 (partially separable functions; Griewank & Toint,
*Partitioned variable metric updates for large structured optimization problems*, Numer.
Math. 39, 1982); Sun, Baldini, Trautman, Murphey, *Move Beyond Trajectories: Distribution
Space Coupling for Crowd Navigation*, RSS 2021 (iterative best response).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from scipy.linalg.lapack import dtrtri as _dtrtri
from torch import Tensor

from ergodic_dso.distributions.preferences import GaussianPreference, ParticlePreference, Preference
from ergodic_dso.problem.coupling import CouplingProblem

__all__ = [
    "SOLVERS",
    "SolveResult",
    "WarmStart",
    "receding_candidates",
    "shift_curvature",
    "shift_multipliers",
    "shift_preference",
    "solve",
]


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
    curvature : Tensor (T, B, B) or None
        The per-step BFGS inverse Hessians of the last inner solve (step-separable problems,
        :class:`_BlockBFGS`), for a warm start (:func:`shift_curvature`); ``None`` otherwise.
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
    curvature: Tensor | None = None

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


def shift_curvature(curvature: Tensor | None, steps: int = 1) -> Tensor | None:
    """Per-step inverse Hessians ``(T, B, B)`` (:attr:`SolveResult.curvature`) shifted like
    :func:`shift_preference` for a receding-horizon warm start: step ``t`` takes step ``t +
    steps``'s, the last repeated."""
    if curvature is None or steps == 0:
        return curvature
    H = curvature
    return torch.cat([H[steps:], H[-1:].expand(min(steps, H.shape[0]), -1, -1)])[: H.shape[0]]

class WarmStart(NamedTuple):
    """One candidate warm start of :func:`solve` (option ``candidates``).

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
    shifted = [shift_preference(p, steps) if isinstance(p, GaussianPreference) else p
               for p in prefs]
    return [
        WarmStart(shifted, shift_multipliers(result.multipliers, T, steps),
                  shift_curvature(result.curvature, steps)),
        WarmStart(prefs, result.multipliers, result.curvature),
    ]


def _select_warm(prob: CouplingProblem, candidates: Sequence[WarmStart], blocks, mu: float):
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
        init = _init_for(prob, cand.preferences)
        x = torch.cat([v.detach().reshape(-1) for v in prob.variables(init)])
        st, vjp = prob.evaluate_vjp(x)
        g = st.constraints.detach()
        C = g.numel()
        lam = torch.zeros(C, dtype=prob.dtype, device=prob.device)
        if cand.multipliers is not None and cand.multipliers.numel() == C:
            lam = cand.multipliers.detach().to(lam).clamp_min(0.0)
        with torch.no_grad():
            grad = vjp(1.0, (lam + mu * g).clamp_min(0.0)).abs()
            viol = _flat_violation(prob, g)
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
            elif problem.modes[i] == "trajectory-weights":
                if w.N != q.N:
                    continue
                lw = w.log_weights[:1].to(q.dtype).expand(q.T, -1)
                init[i] = q.with_weights(lw, normalize=True)
            else:
                init[i] = ParticlePreference(
                    w.particles, w.log_weights, q.bandwidth, validate=False
                )
        else:
            init[i] = w.to(dtype=q.dtype, device=q.device)
    return init


def _flat_violation(problem: CouplingProblem, g: Tensor) -> Tensor:
    """Relative violation from constraint values: log-overlap constraints ``exp(g) - 1``."""
    return problem.relative_violation(g)


class _LBFGSMemory:
    """Limited-memory BFGS inverse Hessian in compact form (Byrd, Nocedal & Schnabel 1994).

    With the ``k <= size`` most recent pairs ``s_i = x_{i+1} - x_i``, ``y_i = g_{i+1} - g_i``
    (oldest first) as rows of ``S, Y (k, n)``, ``R = triu(S Y^T)`` (``R_ij = s_i^T y_j``,
    ``i <= j``), ``D = diag(R)`` and ``gamma = s^T y / y^T y`` of the newest pair,

    .. math:: H = \\gamma I + V^T \\Gamma \\begin{pmatrix} R^{-T} (D + \\gamma Y Y^T) R^{-1}
              & -R^{-T} \\\\ -R^{-1} & 0 \\end{pmatrix} \\Gamma V, \\qquad
              V = \\begin{pmatrix} S \\\\ Y \\end{pmatrix}, \\quad
              \\Gamma = \\mathrm{diag}(I_k, \\gamma I_k),

    the same matrix as the two-loop recursion of :class:`torch.optim.LBFGS`. The pairs sit in
    a ring buffer ``(2, size, n)`` (no copies when the oldest is dropped); the Gram matrices
    ``S Y^T``, ``Y Y^T`` and the middle ``(2k, 2k)`` block are kept in float64 NumPy arrays,
    the block formed once per new pair. A direction ``-H g`` is then three small
    matrix-vector products instead of the ``4k`` vector operations of the two-loop recursion.
    """

    def __init__(self, size: int) -> None:
        self.size = int(size)
        self.V: Tensor | None = None  # (2, size, n): s_i then y_i, in ring order
        self.reset()

    def reset(self) -> None:
        """Forget every pair (``H = I``)."""
        m = self.size
        self.k = 0  # stored pairs
        self.start = 0  # ring slot of the oldest pair
        self.SY = np.zeros((m, m))  # s_a^T y_b, ring slots
        self.YY = np.zeros((m, m))  # y_a^T y_b
        self._upper = np.triu(np.ones((m, m)))
        self.mid: Tensor | None = None  # (2k, 2k), ring order, Gamma folded in
        self.gamma = 1.0

    def push(self, s: Tensor, y: Tensor, ys: float) -> None:
        """Store the pair ``(s, y)`` (``ys = s^T y > 0``), dropping the oldest when full."""
        m = self.size
        if self.V is None or self.V.shape[-1] != s.numel() or self.V.dtype != s.dtype:
            self.V = torch.zeros(2, m, s.numel(), dtype=s.dtype, device=s.device)
            self.k = self.start = 0
        if self.k < m:
            slot = self.k
            self.k += 1
        else:
            slot = self.start
            self.start = (self.start + 1) % m
        k = self.k
        V = self.V
        V[0, slot].copy_(s)
        V[1, slot].copy_(y)
        # products of every stored vector with the new pair: [S s, S y; Y s, Y y]
        P = torch.matmul(V[:, :k], torch.stack([s, y], 1))  # (2, k, 2)
        P = P.numpy() if P.device.type == "cpu" and P.dtype == torch.float64 else (
            P.double().cpu().numpy()
        )
        SY, YY = self.SY, self.YY
        SY[:k, slot] = P[0, :, 1]  # s_a^T y_new
        SY[slot, :k] = P[1, :, 0]  # s_new^T y_b
        YY[:k, slot] = YY[slot, :k] = P[1, :, 1]
        gamma = ys / float(P[1, slot, 1])
        self.gamma = gamma
        # the middle block in chronological order (oldest first), then back to ring order
        wrapped = k == m and self.start != 0
        if wrapped:
            order = (self.start + np.arange(k)) % m
            SYc, YYc = SY[order][:, order], YY[order][:, order]
        else:
            SYc, YYc = SY[:k, :k], YY[:k, :k]
        R = SYc * self._upper[:k, :k]
        Rinv, info = _dtrtri(R, lower=0)
        if info != 0:  # not expected (the diagonal s^T y is positive); start afresh
            self.reset()
            return
        inner = gamma * YYc
        inner.flat[:: k + 1] += np.diagonal(SYc)
        mid = np.zeros((2 * k, 2 * k))
        mid[:k, :k] = Rinv.T @ inner @ Rinv
        mid[:k, k:] = -gamma * Rinv.T
        mid[k:, :k] = -gamma * Rinv
        if wrapped:
            inv = np.empty(k, dtype=np.int64)
            inv[order] = np.arange(k)
            both = np.concatenate([inv, inv + k])
            mid = mid[both][:, both]
        if s.device.type == "cpu" and s.dtype == torch.float64:
            self.mid = torch.from_numpy(mid)
        else:
            self.mid = torch.as_tensor(mid, dtype=s.dtype, device=s.device)

    def direction(self, g: Tensor) -> Tensor:
        """The quasi-Newton direction ``-H g`` (``-g`` without pairs)."""
        if not self.k:
            return g.neg()
        Vk = self.V[:, : self.k]  # (2, k, n)
        t = self.mid @ (Vk @ g).reshape(-1)  # (2k,)
        Hg = (t.view(2, 1, self.k) @ Vk).sum(0).squeeze(0)
        return Hg.add_(g, alpha=self.gamma).neg_()


class _BlockBFGS:
    """Partitioned quasi-Newton model for step-separable problems (Griewank & Toint 1982;
    Nocedal & Wright, section 7.4): one dense BFGS inverse Hessian per time step.

    When the augmented Lagrangian is a sum of per-step terms, ``L(x) = sum_t L_t(x_t)`` with
    ``x_t`` the variables of step ``t`` (every agent's mean and factor at ``t``), its Hessian
    is block diagonal and the block parts ``s_t, y_t`` of a step and its gradient change are
    exact secant pairs of ``L_t``. Each block ``H_t (B, B)`` gets the BFGS update

    .. math:: H_t \\leftarrow (I - \\rho s y^T) H_t (I - \\rho y s^T) + \\rho s s^T,
              \\qquad \\rho = 1 / (y^T s),

    skipped where ``y^T s`` is not positive, and starts at ``(y^T s / y^T y) I`` at its first
    update. All blocks are updated at once (``(T, B, B)`` tensors); the direction is
    ``-H_t g_t`` per block. This keeps the full curvature of every step (``T B^2`` numbers)
    instead of the ``2 m n`` of L-BFGS, and converges in far fewer iterations.

    Parameters
    ----------
    index : Tensor (T, B)
        Flat positions of each block's variables.
    """

    def __init__(self, index: Tensor) -> None:
        self.index = index
        self.reset()

    def reset(self, steps: Tensor | None = None) -> None:
        """Forget every update (``H_t = I``), or only those of the blocks where ``steps
        (T,)`` (bool) is true."""
        if steps is not None and self.H is not None:
            mask = steps.cpu().numpy() if self._np else steps.to(self.index.device)
            if self._np:
                B = self.H.shape[-1]
                self.H[mask] = np.eye(B, dtype=self.H.dtype)
                self.started[mask] = False
            else:
                B = self.H.shape[-1]
                self.H[mask] = torch.eye(B, dtype=self.H.dtype, device=self.H.device)
                self.started[mask] = False
            if bool(mask.all()):
                self.reset()
            return
        self.H = None  # (T, B, B), a tensor or (on the CPU) a NumPy array
        self.started = None  # (T,) bool: block updated at least once
        self.k = 0
        self.gamma = 1.0
        self._np: bool | None = None  # NumPy arithmetic (CPU), decided at the first push

    def warm(self, H: Tensor) -> None:
        """Start from the inverse Hessians ``H (T, B, B)`` (a previous solve's, shifted by
        :func:`shift_curvature`) instead of the identity; ignored on a shape mismatch."""
        T, B = self.index.shape
        if tuple(H.shape) != (T, B, B) or not bool(torch.isfinite(H).all()):
            return
        self._np = self.index.device.type == "cpu"
        if self._np:
            self._index_np = self.index.cpu().numpy()
            self.H = H.detach().cpu().double().numpy().copy()
            self.started = np.ones(T, dtype=bool)
        else:
            self.H = H.detach().to(self.index.device).clone()
            self.started = torch.ones(T, dtype=torch.bool, device=self.index.device)
        self.k = 1

    def push(self, s: Tensor, y: Tensor, ys: float) -> None:
        """Update every block with its part of the pair ``(s, y)`` (``ys = s^T y``)."""
        if self._np is None:
            self._np = s.device.type == "cpu"
            if self._np:
                self._index_np = self.index.cpu().numpy()
        if self._np:
            self._push_numpy(s.numpy(), y.numpy(), ys)
            return
        idx = self.index
        S, Y = s[idx], y[idx]  # (T, B)
        T, B = S.shape
        self.gamma = ys / float(y.dot(y))
        if self.H is None:
            eye = torch.eye(B, dtype=s.dtype, device=s.device)
            self.H = eye.expand(T, B, B).clone()
            self.started = torch.zeros(T, dtype=torch.bool, device=s.device)
        sy = (S * Y).sum(-1)
        yy = (Y * Y).sum(-1)
        # curvature condition per block, with a margin on the angle between s_t and y_t (a
        # block that barely moved has a secant pair made of round-off)
        ok = sy > 1e-8 * torch.sqrt((S * S).sum(-1) * yy)
        # the first update of a block scales its identity by y^T s / y^T y
        scale = torch.where(ok & ~self.started, sy / torch.where(ok, yy, 1.0), 1.0)
        H = self.H * scale[:, None, None]
        rho = torch.where(ok, 1.0 / torch.where(ok, sy, 1.0), 0.0)
        Hy = (H @ Y.unsqueeze(-1)).squeeze(-1)  # (T, B)
        yHy = (Y * Hy).sum(-1)
        upd = (
            -(rho[:, None, None])
            * (S.unsqueeze(-1) * Hy.unsqueeze(-2) + Hy.unsqueeze(-1) * S.unsqueeze(-2))
            + (rho * rho * yHy + rho)[:, None, None] * (S.unsqueeze(-1) * S.unsqueeze(-2))
        )
        new = H + upd
        finite = torch.isfinite(new).flatten(1).all(-1)
        ok = ok & finite
        self.H = torch.where(ok[:, None, None], new, self.H)
        self.started = self.started | ok
        self.k += 1

    def _push_numpy(self, s: np.ndarray, y: np.ndarray, ys: float) -> None:
        """:meth:`push` on NumPy views of CPU tensors (the same update; a third of the
        per-call overhead of the torch version for these small arrays)."""
        idx = self._index_np
        S, Y = s[idx], y[idx]  # (T, B)
        T, B = S.shape
        self.gamma = ys / float(y @ y)
        if self.H is None:
            self.H = np.broadcast_to(np.eye(B, dtype=s.dtype), (T, B, B)).copy()
            self.started = np.zeros(T, dtype=bool)
        sy = np.einsum("tb,tb->t", S, Y)
        yy = np.einsum("tb,tb->t", Y, Y)
        ss = np.einsum("tb,tb->t", S, S)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            ok = sy > 1e-8 * np.sqrt(ss * yy)
            first = ok & ~self.started
            H = self.H if not first.any() else self.H * np.where(
                first, sy / np.where(ok, yy, 1.0), 1.0
            )[:, None, None]
            rho = np.where(ok, 1.0 / np.where(ok, sy, 1.0), 0.0)
            Hy = np.einsum("tab,tb->ta", H, Y)
            yHy = np.einsum("tb,tb->t", Y, Hy)
            SHy = S[:, :, None] * Hy[:, None, :]
            new = H - rho[:, None, None] * (SHy + SHy.transpose(0, 2, 1)) + (
                (rho * rho * yHy + rho)[:, None, None] * (S[:, :, None] * S[:, None, :])
            )
            ok &= np.isfinite(new).reshape(T, -1).all(-1)
        self.H = np.where(ok[:, None, None], new, self.H)
        self.started = self.started | ok
        self.k += 1

    def direction(self, g: Tensor) -> Tensor:
        """``-H_t g_t`` per block; blocks without an update yet take the scaled steepest
        descent ``-gamma g_t`` of L-BFGS (``gamma = s^T y / y^T y`` of the last full step)."""
        if not self.k:
            return g.neg()
        if self._np:
            idx = self._index_np
            G = g.numpy()[idx]
            D = np.einsum("tab,tb->ta", self.H, G)
            D = np.where(self.started[:, None], D, self.gamma * G)
            d = np.zeros(g.shape[0], dtype=D.dtype)
            d[idx] = -D
            return torch.from_numpy(d)
        G = g[self.index]
        D = (self.H @ G.unsqueeze(-1)).squeeze(-1)
        D = torch.where(self.started[:, None], D, self.gamma * G)
        d = torch.zeros_like(g)
        d[self.index] = -D
        return d


def _cubic_min(x1, f1, g1, x2, f2, g2, bounds=None) -> float:
    """Minimiser of the cubic through ``(x1, f1, g1)`` and ``(x2, f2, g2)``, clipped to
    ``bounds`` (default the interval), as in :func:`torch.optim.lbfgs._cubic_interpolate`."""
    lo, hi = bounds if bounds is not None else (min(x1, x2), max(x1, x2))
    if not all(math.isfinite(v) for v in (f1, g1, f2, g2)):  # a step too far: bisect
        return (lo + hi) / 2.0
    d1 = g1 + g2 - 3 * (f1 - f2) / (x1 - x2)
    d2_square = d1 * d1 - g1 * g2
    if d2_square >= 0:
        d2 = math.sqrt(d2_square)
        if x1 <= x2:
            pos = x2 - (x2 - x1) * ((g2 + d2 - d1) / (g2 - g1 + 2 * d2))
        else:
            pos = x1 - (x1 - x2) * ((g1 + d2 - d1) / (g1 - g2 + 2 * d2))
        return min(max(pos, lo), hi)
    return (lo + hi) / 2.0


def _strong_wolfe(
    fg, x, t, d, f, g, gtd, aux=None, c1=1e-4, c2=0.9, tolerance_change=1e-9, max_ls=25
):
    """Strong Wolfe line search along ``d`` from ``x`` (``f, g, gtd`` at ``x``): the
    bracketing and cubic zoom of :func:`torch.optim.lbfgs._strong_wolfe` (same steps, same
    decisions), on Python floats. ``fg(x) -> (f, g, aux)``; ``aux`` is the one at ``x``.

    Returns ``(f, g, aux, t, evaluations)`` at the accepted step ``t``.
    """
    d_norm = float(d.abs().max())
    f_new, g_new, aux_new = fg(x + t * d)
    evals = 1
    # a non-finite value (a step so long that a spread overflows): back off by 10 first
    while not math.isfinite(f_new) and evals < max_ls:
        t *= 0.1
        f_new, g_new, aux_new = fg(x + t * d)
        evals += 1
    gtd_new = float(g_new.dot(d))
    t_prev, f_prev, g_prev, gtd_prev, aux_prev = 0.0, f, g, gtd, aux
    done = False
    ls_iter = 0
    bracket = bracket_f = bracket_g = bracket_gtd = bracket_aux = None
    while ls_iter < max_ls:
        if f_new > (f + c1 * t * gtd) or (ls_iter > 1 and f_new >= f_prev):
            bracket, bracket_f = [t_prev, t], [f_prev, f_new]
            bracket_g, bracket_gtd = [g_prev, g_new], [gtd_prev, gtd_new]
            bracket_aux = [aux_prev, aux_new]
            break
        if abs(gtd_new) <= -c2 * gtd:
            bracket, bracket_f, bracket_g, bracket_aux = [t], [f_new], [g_new], [aux_new]
            done = True
            break
        if gtd_new >= 0:
            bracket, bracket_f = [t_prev, t], [f_prev, f_new]
            bracket_g, bracket_gtd = [g_prev, g_new], [gtd_prev, gtd_new]
            bracket_aux = [aux_prev, aux_new]
            break
        min_step = t + 0.01 * (t - t_prev)
        max_step = t * 10
        tmp = t
        t = _cubic_min(t_prev, f_prev, gtd_prev, t, f_new, gtd_new, bounds=(min_step, max_step))
        t_prev, f_prev, g_prev, gtd_prev, aux_prev = tmp, f_new, g_new, gtd_new, aux_new
        f_new, g_new, aux_new = fg(x + t * d)
        evals += 1
        gtd_new = float(g_new.dot(d)) if math.isfinite(f_new) else math.nan
        ls_iter += 1
    if ls_iter == max_ls:
        bracket, bracket_f, bracket_g = [0.0, t], [f, f_new], [g, g_new]
        bracket_aux = [aux, aux_new]
        bracket_gtd = [gtd, gtd_new]
    insuf_progress = False
    low, high = (0, 1) if bracket_f[0] <= bracket_f[-1] else (1, 0)
    while not done and ls_iter < max_ls:
        if abs(bracket[1] - bracket[0]) * d_norm < tolerance_change:
            break
        t = _cubic_min(
            bracket[0], bracket_f[0], bracket_gtd[0], bracket[1], bracket_f[1], bracket_gtd[1]
        )
        eps = 0.1 * (max(bracket) - min(bracket))
        if min(max(bracket) - t, t - min(bracket)) < eps:
            if insuf_progress or t >= max(bracket) or t <= min(bracket):
                t = max(bracket) - eps if abs(t - max(bracket)) < abs(t - min(bracket)) else (
                    min(bracket) + eps
                )
                insuf_progress = False
            else:
                insuf_progress = True
        else:
            insuf_progress = False
        f_new, g_new, aux_new = fg(x + t * d)
        evals += 1
        gtd_new = float(g_new.dot(d)) if math.isfinite(f_new) else math.nan
        ls_iter += 1
        if not (f_new <= (f + c1 * t * gtd) and f_new < bracket_f[low]):
            bracket[high], bracket_f[high], bracket_g[high] = t, f_new, g_new
            bracket_gtd[high], bracket_aux[high] = gtd_new, aux_new
            low, high = (0, 1) if bracket_f[0] <= bracket_f[1] else (1, 0)
        else:
            if abs(gtd_new) <= -c2 * gtd:
                done = True
            elif gtd_new * (bracket[high] - bracket[low]) >= 0:
                bracket[high], bracket_f[high], bracket_g[high] = (
                    bracket[low],
                    bracket_f[low],
                    bracket_g[low],
                )
                bracket_gtd[high], bracket_aux[high] = bracket_gtd[low], bracket_aux[low]
            bracket[low], bracket_f[low], bracket_g[low] = t, f_new, g_new
            bracket_gtd[low], bracket_aux[low] = gtd_new, aux_new
    t = bracket[low]
    return bracket_f[low], bracket_g[low], bracket_aux[low], t, evals


@dataclass
class _InnerResult:
    x: Tensor
    f: float
    g: Tensor
    aux: object
    iterations: int
    evaluations: int


def _lbfgs(
    fg,
    x: Tensor,
    f: float,
    g: Tensor,
    aux,
    memory: _LBFGSMemory,
    max_iter: int,
    tolerance_grad: float,
    tolerance_change: float,
    deadline: float = math.inf,
) -> _InnerResult:
    """Minimise from ``x`` (``f, g, aux = fg(x)`` given) by L-BFGS with the strong Wolfe
    line search, the iteration and stopping rules of :class:`torch.optim.LBFGS` (``lr = 1``,
    ``max_eval = 1.25 max_iter`` evaluations counting the one at ``x``), except that the
    curvature pairs live in ``memory``, which the caller may keep from an earlier call (an
    augmented Lagrangian subproblem with other multipliers): the first step is then a
    quasi-Newton step of length 1 instead of ``-g`` scaled to ``min(1, 1/|g|_1)``.

    A quasi-Newton direction that is not a descent direction, or along which the line
    search finds no decrease, discards the model (the next step is steepest descent).
    Stops early (after a completed iteration) once ``time.perf_counter()`` passes
    ``deadline``. Returns the point reached, its ``f, g, aux``, the iterations and the
    evaluations made (not counting the one at ``x``).
    """
    max_eval = max_iter * 5 // 4
    evals = 1  # the evaluation at x, as torch counts it
    n_iter = 0
    if float(g.abs().max()) <= tolerance_grad:
        return _InnerResult(x, f, g, aux, 0, 0)
    prev_g: Tensor | None = None
    d = g
    t = 1.0
    while n_iter < max_iter:
        n_iter += 1
        if prev_g is not None:
            y = g - prev_g
            s = d * t
            ys = float(y.dot(s))
            if ys > 1e-10:
                memory.push(s, y, ys)
        if memory.k:
            d = memory.direction(g)
            t = 1.0
        elif prev_g is None:
            d = g.neg()
            t = min(1.0, 1.0 / float(g.abs().sum()))
        else:  # no pair accepted yet: scaled steepest descent, as torch
            d = g.mul(-memory.gamma)
            t = 1.0
        prev_g, prev_f = g, f
        gtd = float(g.dot(d))
        model = memory.k > 0
        if gtd > -tolerance_change:
            if model and RESTART:  # not a descent direction: forget the model
                memory.reset()
                prev_g = None
                continue
            break
        f_new, g_new, aux_new, t, ls_evals = _strong_wolfe(
            fg, x, t, d, f, g, gtd, aux, max_ls=max_eval - evals
        )
        evals += ls_evals
        if RESTART and model and not f_new < f and evals < max_eval:
            # no decrease along the quasi-Newton direction (a model kept from another
            # subproblem or another call can be that wrong): forget it, steepest descent
            memory.reset()
            prev_g = None
            continue
        if not math.isfinite(f_new):  # no finite point along d: stop where we are
            break
        f, g, aux = f_new, g_new, aux_new
        x = x + t * d
        if n_iter == max_iter or evals >= max_eval:
            break
        if float(g.abs().max()) <= tolerance_grad:
            break
        if float((d * t).abs().max()) <= tolerance_change:
            break
        if abs(f - prev_f) < tolerance_change:
            break
        if time.perf_counter() > deadline:
            break
    return _InnerResult(x, f, g, aux, n_iter, evals - 1)


#: Use the per-step block BFGS model (:class:`_BlockBFGS`) for step-separable problems.
BLOCK_QUASI_NEWTON = True
#: The penalty grows while the violation exceeds this many times ``tol`` and did not fall
#: to a quarter of the previous one (a violation stalled between ``tol`` and this many times
#: ``tol`` never raises it; 1 fixes such stalls in the closed loop but not every test).
PENALTY_FLOOR = 10.0
#: Also raise the penalty when the inner solve stalls (at most one step) with the violation
#: between ``tol`` and ``PENALTY_FLOOR tol`` (see :func:`_solve_al`).
STALL_PENALTY = True
#: Restart from steepest descent when a quasi-Newton step fails (see :func:`_lbfgs`).
RESTART = True
#: Stop on the KKT conditions as well as on the settled objective (see :func:`_solve_al`).
KKT_STOP = True
#: On a penalty increase, forget the per-step curvature only where a constraint is active.
PARTIAL_RESET = True
#: Largest block (variables per time step) for :class:`_BlockBFGS`; L-BFGS beyond.
MAX_BLOCK = 64


def _step_blocks(prob: CouplingProblem, shapes: Sequence[torch.Size]) -> Tensor | None:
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
    time_limit: float | None = None,
    curvature: Tensor | None = None,
    candidates: Sequence[WarmStart] | None = None,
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

    The inner minimiser (:func:`_lbfgs`) is a quasi-Newton iteration with a strong Wolfe
    line search on the flattened variables, its model per-step BFGS blocks
    (:class:`_BlockBFGS`) for step-separable problems and L-BFGS (``history_size`` pairs)
    otherwise. The model is kept from one outer iteration to the next while the penalty stays
    the same (the subproblems differ only in the multipliers there), and dropped when the
    penalty grows. The evaluation at the point an inner solve stops gives the constraint
    values of the multiplier update (no separate evaluation).
    """
    t0 = time.perf_counter()
    if gtol is None:
        gtol = 1e-9 if problem.dtype == torch.float64 else 1e-6
    if candidates:
        if warm_start is not None or multipliers is not None or curvature is not None:
            raise ValueError("give either candidates or warm_start/multipliers/curvature")
        warm_start = candidates[0].preferences
    warm_prefs = warm_start.preferences if isinstance(warm_start, SolveResult) else warm_start
    if multipliers is None and isinstance(warm_start, SolveResult):
        multipliers = warm_start.multipliers
    prob = problem.with_init(_init_for(problem, warm_prefs)) if warm_prefs else problem
    _check_particle_feasibility(prob)
    x0 = prob.variables()
    mu = float(penalty)
    history: list[dict] = []
    status, message = "max_iterations", ""
    if not x0:  # nothing free: evaluate only
        with torch.no_grad():
            state = prob.evaluate(x0)
        C = state.constraints.numel()
        lam = torch.zeros(C, dtype=prob.dtype, device=prob.device)
        viol = float(_flat_violation(prob, state.constraints).max()) if C else 0.0
        status = "converged" if viol <= tol else "infeasible"
        return _result(
            prob, state, lam, mu, history, 0, 0, 0, t0, status,
            "no free agent; constraints evaluated only",
        )
    shapes = [v.shape for v in x0]
    sizes = [v.numel() for v in x0]
    x = torch.cat([v.detach().reshape(-1) for v in x0])
    tol_change = 1e-12 if prob.dtype == torch.float64 else 1e-8
    n_eval = 0
    lam: Tensor | None = None
    lam_sq = 0.0

    def fg(z: Tensor):
        """Augmented Lagrangian, its gradient and the problem state at ``z``.

        ``L = f + (sum_c max(0, lam_c + mu g_c)^2 - |lam|^2) / (2 mu)``, whose gradient is
        the vector-Jacobian product of ``(f, g)`` with weights ``(1, max(0, lam + mu g))``.
        """
        nonlocal n_eval, lam, lam_sq
        n_eval += 1
        st, vjp = prob.evaluate_vjp(z)
        g_c = st.constraints.detach()
        if lam is None:  # first evaluation: the constraint count is known now
            lam = torch.zeros(g_c.numel(), dtype=prob.dtype, device=prob.device)
            if multipliers is not None and multipliers.numel() == g_c.numel():
                lam = multipliers.detach().to(lam).clamp_min(0.0).clone()
            lam_sq = float(lam.square().sum())
        f = float(st.objective.detach())
        if g_c.numel():
            shifted = (lam + mu * g_c).clamp_min(0.0)
            f += (float(shifted.square().sum()) - lam_sq) / (2.0 * mu)
        else:
            shifted = g_c
        if not math.isfinite(f):
            # a trial step too far (an overflowing spread): the line search backs off
            return math.inf, torch.full_like(z, math.nan), st
        return f, vjp(1.0, shifted), st

    blocks = _step_blocks(prob, shapes) if BLOCK_QUASI_NEWTON else None
    memory = _BlockBFGS(blocks) if blocks is not None else _LBFGSMemory(history_size)
    if candidates:
        # per step only where the steps are independent (a motion's steps are coupled)
        sel_blocks = blocks if prob.motion is None else None
        x, multipliers, curvature, used = _select_warm(prob, candidates, sel_blocks, mu)
        n_eval += used
    if curvature is not None and blocks is not None:
        memory.warm(curvature)
    prev_viol = math.inf
    prev_obj = math.inf
    state = None
    bar = _progress(progress, max_outer)
    inner_total = 0
    deadline = math.inf if time_limit is None else t0 + float(time_limit)
    best = None  # (infeasible?, objective or violation, state) of the best inner end point
    for outer in range(max_outer):
        f, grad, aux = fg(x)
        res = _lbfgs(fg, x, f, grad, aux, memory, max_inner, gtol, tol_change, deadline)
        if not math.isfinite(res.f):
            status, message = "failed", "non-finite augmented Lagrangian"
            break
        x, state = res.x, res.aux
        inner = res.iterations
        inner_total += inner
        stationary = float(res.g.abs().max()) <= gtol
        with torch.no_grad():
            g = state.constraints.detach()
            C = g.numel()
            viol = float(_flat_violation(prob, g).max()) if C else 0.0
            obj = float(state.objective)
            comp = 0.0
            if C:
                lam = (lam + mu * g).clamp_min(0.0)
                lam_sq = float(lam.square().sum())
                # complementarity gap |lam+^T g| = |f - L(x, lam+)|, in objective units
                comp = float((lam * g).sum().abs())
        key = (viol > tol, obj if viol <= tol else viol)
        if best is None or key < best[:2]:
            best = (*key, state)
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
        kkt = KKT_STOP and stationary and comp <= ftol * (1.0 + abs(obj))
        if viol <= tol and (settled or kkt or C == 0):
            status = "converged"
            break
        if time.perf_counter() > deadline:
            status = "time_limit"
            state = best[2]
            message = f"time limit of {time_limit:.3g} s reached after {outer + 1} outer " + (
                f"iterations; no feasible iterate, the least violating one ({best[1]:.3g})"
                if best[0]
                else "iterations; the best feasible iterate"
            )
            break
        # the penalty grows while the violation stays well above tol, and also when it is
        # between tol and PENALTY_FLOOR tol but the inner solve no longer moves (at most one
        # step, the violation down by less than half): the multiplier steps mu g are then
        # too small to make progress at this penalty
        stalled = STALL_PENALTY and inner <= 1 and viol > tol and viol > 0.5 * prev_viol
        if C and (viol > max(0.25 * prev_viol, PENALTY_FLOOR * tol) or stalled):
            if mu >= max_penalty:
                status = "infeasible"
                message = (
                    f"constraints still violated by {viol:.3g} (relative) at the "
                    f"largest penalty {mu:.3g}: the safety bound cannot be met"
                )
                break
            mu = min(mu * penalty_growth, max_penalty)
            if isinstance(memory, _BlockBFGS) and not prob.aggregate and PARTIAL_RESET:
                # another penalty: another curvature, but only in the steps where a
                # constraint enters the penalty (lam_c + mu g_c > 0 for the new lam, mu)
                active = ((lam + mu * g) > 0).reshape(-1, prob.T).any(0)
                memory.reset(active)
            else:
                memory.reset()  # another penalty: another curvature
        prev_viol, prev_obj = viol, obj
    if bar is not None:
        bar.close()
    if state is None:
        with torch.no_grad():
            variables = [p.view(s) for p, s in zip(x.split(sizes), shapes, strict=True)]
            state = prob.evaluate(variables)
    if lam is None:
        lam = torch.zeros(state.constraints.numel(), dtype=prob.dtype, device=prob.device)
    out = _result(
        prob, state, lam, mu, history, len(history), inner_total, n_eval, t0, status, message
    )
    if isinstance(memory, _BlockBFGS) and memory.H is not None:
        H = memory.H
        out.curvature = torch.from_numpy(H.copy()) if isinstance(H, np.ndarray) else H.clone()
    return out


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
        objective=float(state.objective.detach()),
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
    from ergodic_dso.distributions.preferences import log_cross_kernel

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


_IBR_SKIP = 1e-7  # ibr leaves out steps whose scaled kernel entries all lie below this


def _solve_ibr(
    problem: CouplingProblem,
    warm_start: Sequence[Preference] | SolveResult | None = None,
    n_iters: int = 20,
    beta: float = 1.0,
) -> SolveResult:
    """Multiplicative weights: ``log w_i = log wbar_i - beta sum_j (K_ij w_j) / b_ij``.

    Agents are updated in turn (Gauss-Seidel) from their reference weights ``wbar_i``, over
    the problem's pairs. The kernel ``K_ij`` is the overlap kernel of the problem; dividing
    by the bound makes ``beta`` dimensionless. Walls and the bounds as constraints are
    ignored. Each pair's ``(T, N, N)`` table is built once, into the problem's tables (the
    final evaluation reuses it); the iteration reads float32 copies of it and of its
    transpose, so that every product is a row-vector product (``w^T K``, the fast form on
    the CPU), and skips the steps where every entry of ``K_ij / b_ij`` is below 1e-7.
    """
    t0 = time.perf_counter()
    warm_prefs = warm_start.preferences if isinstance(warm_start, SolveResult) else warm_start
    prob = problem.with_init(_init_for(problem, warm_prefs)) if warm_prefs else problem
    for i in prob.free_agents:
        if not isinstance(prob.init[i], ParticlePreference) or prob.modes[i] not in (
            "weights",
            "trajectory-weights",
        ):
            raise ValueError(
                "ibr needs every free agent to be particles with mode 'weights' or "
                "'trajectory-weights'"
            )
    prefs = list(prob.init)
    with torch.no_grad():
        # (T', N_j, N_i) tables and per-step scales (T', 1) such that the row-vector
        # products give sum_j K_ij w_j / b_ij: the cached table for the pair's second
        # agent, a transposed copy for its first, in float32 (the products are bounded by
        # memory traffic; entries in [0, 1], the costs to about 1e-7 relative). Steps where
        # every scaled entry is below _IBR_SKIP are left out: their cost, at most that, is
        # below the float32 resolution of an O(1) cost.
        kdt = torch.float32
        left: dict[int, list[tuple[Tensor, Tensor, Tensor, int]]] = {
            i: [] for i in range(prob.A)
        }
        for i, j in prob.pairs:
            # (T, N_i, N_j), largest entry 1 per step, kept in the problem's tables
            K, c = prob.particle_tables.kernel(i, j, prefs[i], prefs[j])
            scale = torch.exp(c - prob._log_bounds[(i, j)])
            steps = torch.nonzero(scale > _IBR_SKIP).squeeze(-1)
            if steps.numel() == 0:
                continue
            # (no float64 copy of the whole table on the way)
            K32 = K.to(kdt) if steps.numel() == K.shape[0] else K[steps].to(kdt)
            sc = scale[steps].unsqueeze(-1)
            left[j].append((K32, sc, steps, i))  # agent j's cost: w_i^T K_ij
            if i in prob.free_agents:  # agent i's: w_j^T K_ij^T
                left[i].append((K32.transpose(-1, -2).contiguous(), sc, steps, j))
        lw = {i: prefs[i].log_weights.clone() for i in range(prob.A)}
        ref = {i: prob.references[i].log_weights for i in prob.free_agents}
        for _ in range(n_iters):
            for i in prob.free_agents:
                cost = torch.zeros_like(lw[i])
                for table, sc, steps, j in left[i]:
                    wj = lw[j][steps].exp().to(kdt).unsqueeze(-2)
                    prod = sc * (wj @ table).squeeze(-2).to(cost.dtype)
                    cost = cost.index_add(0, steps, prod)
                if prob.modes[i] == "trajectory-weights":
                    # one weight per trajectory: the cost summed over the steps
                    cost = cost.sum(0, keepdim=True).expand_as(cost)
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


def _solve_dual(problem: CouplingProblem, **options) -> SolveResult:
    """Weights-only particle problems: :func:`ergodic_dso.solvers.dual.solve_dual`."""
    from ergodic_dso.solvers.dual import solve_dual

    return solve_dual(problem, **options)


def _solve_trajectory_dual(problem: CouplingProblem, **options) -> SolveResult:
    """Trajectory-weight particle problems (plans that are motions):
    :func:`ergodic_dso.solvers.trajectory.solve_trajectory_dual`."""
    from ergodic_dso.solvers.trajectory import solve_trajectory_dual

    return solve_trajectory_dual(problem, **options)


SOLVERS = {
    "al": _solve_al,
    "ibr": _solve_ibr,
    "dual": _solve_dual,
    "trajectory-dual": _solve_trajectory_dual,
}


def solve(problem: CouplingProblem, method: str = "al", **options) -> SolveResult:
    """Solve a coupling problem.

    Parameters
    ----------
    problem : CouplingProblem
    method : {"al", "dual", "trajectory-dual", "ibr"}
        Augmented Lagrangian (default, every problem), the dual solver for weights-only
        particle problems (:func:`ergodic_dso.solvers.dual.solve_dual`; much faster there), the
        dual solver for trajectory-weight particle problems with motion constraints
        (:func:`ergodic_dso.solvers.trajectory.solve_trajectory_dual`), or iterative best
        response (particles only, no constraint).
    **options
        ``"al"``: ``warm_start`` (a :class:`SolveResult` or preferences; multipliers are
        reused from a result), ``tol`` (relative violation, default ``1e-4``), ``ftol``,
        ``max_outer``, ``max_inner``, ``penalty``, ``penalty_growth``, ``max_penalty``,
        ``multipliers``, ``history_size`` (L-BFGS pairs, where the per-step BFGS model does
        not apply), ``progress``, ``gtol`` (the inner gradient tolerance, max-norm),
        ``time_limit`` (a real-time budget in seconds: the best iterate so far, status
        ``"time_limit"``). Every
        method: ``threads`` (intra-op CPU threads during the solve, default 1; ``None``
        leaves torch's setting). ``"ibr"``: ``warm_start``, ``n_iters``, ``beta``.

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
