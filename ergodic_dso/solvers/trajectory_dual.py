"""Shared-weight (trajectory) coupling: one weight vector per agent for all check times.

Each agent ``i`` holds ``N_i`` trajectory samples with positions ``X_i[s, n]`` (``d``-dim) at
``S`` check times and ONE weight vector ``w_i`` on the simplex shared by all check times (as in
DistNav / BRNE), stored as log-weights. Its kernel density surrogate at check time ``s`` is
``p_i^s(x) = sum_n w_{i,n} N(x; X_i[s, n], h_i[s]^2 I)``. With the free agents ``F`` (the others
fixed at their given weights), :func:`solve_trajectory_weights` solves

.. math::

    \\min_{w_i \\in \\Delta_{N_i},\\ i \\in F} \\; c \\sum_{i \\in F} KL(w_i \\| r_i)
    \\quad \\text{s.t.} \\quad
    s_{ij}^s = w_i^\\top K_{ij}^s w_j \\le b_{ij}^s \\ \\ \\forall (i, j) \\in \\text{pairs}, s,
    \\qquad w_i^\\top m_i^s \\le p_{wall} \\ \\ \\forall i \\in F \\text{ with walls}, s,

with ``c`` = ``weight``, ``r_i`` the reference weights and the collision table
``K_ij^s[n, m] = N(X_i[s, n] - X_j[s, m]; 0, (h_i[s]^2 + h_j[s]^2 + extra_var) I_d)``
(the overlap ``int p_i^s p_j^s`` when ``extra_var = 0``), ``m_i^s[n]`` the wall mass of particle
``n`` at check time ``s``. Everything is solved in *ratio units*: ``K~ = K / b`` and
``m~ = m / p_wall``, so every constraint reads ``value <= 1``.

**Exact pruning.** Weights are probability vectors, so ``s_ij^s <= max_nm K~[n, m]``. The
largest entry is bounded from the gap between the bounding boxes of the two clouds; a block
whose bound is at most 1 can never be violated and its table is never built. The tables of
the remaining *candidate* blocks are built (in chunks), and a block is dropped when its exact
largest entry is at most 1; a block with a fixed partner ``j`` is reduced to the vector
``c = K~ w_j`` (then ``s <= max_n c_n``) and dropped when ``max c <= 1``. Walls are dropped when
``max_n m~[n] <= 1``. Tables are built in chunks as one batched product of augmented
coordinates (centred on the block) followed by an in-place ``exp``.

**Cold blocks.** A free-free block whose overlap at the start weights ``w0`` is below
``_HOT`` (0.9) of its bound keeps only its fields ``c0 = K~ w0_j`` and ``d0 = K~^T w0_i``,
not its table, and stays out of the iteration. With ``rho_j = max_m w_j,m / w0_j,m``,
``K~ w_j <= rho_j c0`` entrywise, so ``s <= min(rho_j w_i^T c0, rho_i d0^T w_j)`` bounds it at
every iterate without the table. A block whose bound exceeds ``_PROMOTE`` (0.95) is rebuilt:
it joins the iteration when its exact overlap is at least ``_HOT`` (the multipliers of the
new constraints start at 0 and the extrapolation restarts), else its fields are taken anew at
the current weights. The remaining *hot* constraints are iterated on; their fields are stored
on their (at most two) free agents only.

**Infeasibility, up front.** For any weights, ``s >= min_nm K~[n, m]`` (two free agents),
``s >= min_n (K~ w_j)[n]`` (fixed partner) and ``w^T m~ >= min_n m~[n]`` (minimum over the
support of the reference): if such a lower bound exceeds 1 the problem is ``"infeasible"`` and
is returned at once (with the starting weights).

**Algorithm (sequential convex programming with an exact dual).** At the current weights
``w`` the bilinear constraints are linearised, ``w_i'^T c + d^T w_j' <= 1 + s`` with
``c = K~ w_j``, ``d = K~^T w_i`` and ``s = w_i^T K~ w_j`` (exact at ``w' = w``); fixed-partner and
wall constraints are linear already, ``g^T w_i' <= 1``. The convex subproblem with a proximal
term, ``min sum_i KL(w_i' || r_i) + tau KL(w_i' || w_i)`` s.t. the linear constraints, is solved
through its dual: with ``g_{e,i}`` the field of constraint ``e`` on agent ``i``,

.. math::

    \\log w_i'(\\lambda) = \\frac{\\log r_i + \\tau \\log w_i - \\sum_e \\lambda_e g_{e,i}}
    {1 + \\tau} - \\log Z_i(\\lambda), \\qquad
    D(\\lambda) = -(1 + \\tau) \\sum_i \\log Z_i(\\lambda) - \\sum_e \\lambda_e \\rho_e,

(``rho_e = 1 + s_e`` for two free agents, 1 otherwise), a smooth concave function maximised
over ``lambda >= 0`` by projected Newton steps (Bertsekas 1982) with an Armijo line search:
``grad D = sum_i E_{w_i'}[g_{e,i}] - rho_e``, ``-hess D = sum_i Cov_{w_i'}(g_e, g_f) / (1 +
tau)``, restricted to the constraints that are not held at ``lambda = 0``. The dual runs in
float64 (it is small: constraints x particles); the tables stay in the problem's dtype.
``w <- w'`` (with Anderson extrapolation) and ``tau = 0.3`` (0 while no iterated constraint
couples two free agents, where one dual solve is the exact optimum). One
multiplier is shared by the two agents of a pair, so a fixed point is a KKT point of the
joint problem.

**Stopping.** ``"converged"`` when every constraint holds to ``tol`` (``value <= 1 + tol``) and
the iterate is a KKT point to ``gtol``: with the current multipliers ``lambda`` (per unit
``weight``) and the fields at the current weights, the stationary weights of the Lagrangian on
the simplex, ``w_i^*(lambda) = softmax(log r_i - sum_e lambda_e g_{e,i})``, are within
``||w_i - w_i^*||_1 <= gtol`` of ``w_i`` for every free agent, and complementarity
``lambda_e max(1 - value_e, 0) <= gtol``. ``"infeasible"`` when detected up front, when the
dual of a subproblem rises past the largest primal objective on the simplices (weak
duality: no weights meet its constraints, ``_Dual``; a proof for a problem whose
constraints are all linear, fixed partners and walls; for two free agents a statement
about the linearisation at the current weights, as the next rule), when the multipliers
run to their cap, or when the iteration stalls violated; ``"max_iterations"`` otherwise.
Reported multipliers are in objective units: ``mu = weight * lambda``, so that
``weight * grad KL + sum_e mu_e grad(value_e)`` is constant on the support of each ``w_i``.

**Compiled CPU kernels.** Where numba is installed and the problem is on the CPU
(``backend="auto"``, the default; ``"torch"`` forces tensor operations), three hot parts run
as numba kernels (:mod:`~ergodic_dso.solvers._trajectory_dual_numba`): the subproblem's
dual (its projected Newton steps, factorisations and line search: one call instead of about
a hundred tensor operations per Newton step), the table build of the free-free blocks (one
sweep per table computes its exponents, their exponentials with the fast exp of the
per-step dual's kernels, the largest entry, the smallest on the supports and both fields),
and, in :func:`~ergodic_dso.solvers.trajectory.solve_trajectory_dual`, the particles' wall
masses (a cell many deviations away left out, as in the Gaussian wall masses). Their sums
run in index order (four fixed partial sums in the table sweep), with no reassociation.
``tests/solvers/test_trajectory_dual.py`` holds them to the tensor operations: the duals'
optima to 1e-10, the tables to the fast exp's accuracy, whole solves to 1e-5.

References: Boyd & Vandenberghe, *Convex Optimization* (2004), ch. 5 (duality, entropy);
Bertsekas, *Projected Newton methods for optimization problems with simple constraints*,
SIAM J. Control Optim. 20 (1982); Nocedal & Wright, *Numerical Optimization* (2006), ch. 18.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from types import ModuleType
from typing import NamedTuple

import torch
from torch import Tensor

from ergodic_dso._compat import kernel_module, optional_module
from ergodic_dso.solvers.result import Status

__all__ = [
    "TrajectoryWeightsProblem",
    "TrajectoryWeightsResult",
    "compile_kernels",
    "solve_trajectory_weights",
]

_MIX = 1e-9  # share of the reference mixed into a free agent's start (keeps its support)
_LAM_CAP = 1e8  # multipliers (per unit weight) at this cap: the subproblem is infeasible
# table entries (ratio units) and weights below exp(floor) are flushed to 0 in the products:
# negligible, and their products would be subnormal numbers (very slow arithmetic)
_EXP_FLOOR = {torch.float32: -40.0, torch.float64: -300.0}
_CHUNK = 1 << 20  # table entries built per chunk
_HOT = 0.9  # free-free blocks below this share of their bound at the start are cold
_PROMOTE = 0.95  # a cold block whose bound exceeds this share is rebuilt
_TAU0 = 0.3  # proximal weight when two free agents share a constraint
_AA_MEMORY = 6  # Anderson acceleration memory (outer iterations)
_AA_CLAMP = 3.0  # largest change of a log-weight made by extrapolation
_STALL = 50  # iterations without progress of a violated iterate before "infeasible"
_STEP_STALL = 1e-7  # ... or a violated iterate that no longer moves (l1 change of weights)


@dataclass
class TrajectoryWeightsProblem:
    """Inputs of :func:`solve_trajectory_weights` (``A`` agents, ``S`` check times).

    Attributes
    ----------
    particles : list of Tensor, per agent ``(S, N_i, d)``: sample positions at the check times.
    log_ref : list of Tensor, per agent ``(N_i,)``: reference log-weights ``log r_i``,
        normalised (``logsumexp == 0``); ``-inf`` entries are excluded from the support.
    bandwidth : list of Tensor, per agent ``(S,)``: kernel std ``h_i[s] > 0``.
    free : list of bool, per agent: whether its weights are optimised.
    pairs : list of ``(i, j)`` with ``i < j``, at least one of them free.
    log_bounds : Tensor ``(n_pairs, S)``: ``log b_ij^s`` (``+inf``: no constraint).
    extra_var : float, collision-kernel variance added to every pair's kernel variance.
    wall_mass : None or list (per agent) of None or Tensor ``(S, N_i)`` in ``[0, 1]``.
    max_wall_mass : float, ``p_wall > 0``.
    weight : float, objective scale ``c > 0`` (the number of steps the KL counts for).
    log_init : None or list of Tensor, per agent ``(N_i,)``: start weights of the free agents
        and the fixed weights of the others (default ``log_ref``); normalised on input.
    """

    particles: list[Tensor]
    log_ref: list[Tensor]
    bandwidth: list[Tensor]
    free: list[bool]
    pairs: list[tuple[int, int]]
    log_bounds: Tensor
    extra_var: float = 0.0
    wall_mass: list[Tensor | None] | None = None
    max_wall_mass: float = 0.01
    weight: float = 1.0
    log_init: list[Tensor] | None = None


@dataclass
class TrajectoryWeightsResult:
    """Output of :func:`solve_trajectory_weights`.

    Attributes
    ----------
    log_weights : list of Tensor, per agent ``(N_i,)``, normalised (fixed agents: their weights).
    objective : float, ``weight * sum_{i free} KL(w_i || r_i)``.
    max_violation : float, ``max`` over constraints of ``max(value / bound - 1, 0)`` (exact:
        pruned constraints cannot be violated).
    overlaps : Tensor ``(n_pairs, S)``: ``s_ij^s / b_ij^s``. Exact where ``overlap_exact``;
        elsewhere (pruned blocks, whose table was never built, and cold blocks) an upper
        bound, at most 1.
    wall_ratio : Tensor ``(A, S)`` or None: ``w_i^T m_i^s / p_wall`` (exact; rows of agents
        without walls 0; fixed agents are reported but not constrained); None without walls.
    iterations : int, outer (SCP) iterations.
    status : Status, ``"converged"``, ``"infeasible"`` or ``"max_iterations"``.
    multipliers : Tensor ``(n_pairs, S)`` or None: pair multipliers ``mu`` in objective units
        per ratio unit (0 for pruned blocks).
    wall_multipliers : Tensor ``(A, S)`` or None: the same for the wall constraints.
    overlap_exact : Tensor ``(n_pairs, S)`` bool: where ``overlaps`` is exact.
    stationarity : float, ``max_i ||w_i - w_i^*(lambda)||_1`` at the returned weights.
    hot_blocks : int, pair blocks iterated on at the end (after pruning; cold blocks not
        counted).
    info : dict, solver counters: ``newton``, ``constraints``, ``tau``, ``complementarity``,
        ``cold_blocks`` (cold at the end), ``promoted`` (cold blocks that joined the
        iteration), ``rebuilt`` (tables of cold blocks rebuilt).
    """

    log_weights: list[Tensor]
    objective: float
    max_violation: float
    overlaps: Tensor
    wall_ratio: Tensor | None
    iterations: int
    status: Status
    multipliers: Tensor | None
    wall_multipliers: Tensor | None = None
    overlap_exact: Tensor | None = None
    stationarity: float = float("nan")
    hot_blocks: int = 0
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- validation


def _check_tensor(name: str, t: object, shape: tuple[int | None, ...], what: str) -> Tensor:
    if not isinstance(t, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    dims = zip(shape, t.shape, strict=False)
    ok = t.dim() == len(shape) and all(s is None or s == n for s, n in dims)
    if not ok:
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {what} = {want}, got {tuple(t.shape)}")
    return t


def _check_values(
    name: str, t: Tensor, allow_neg_inf: bool = False, allow_pos_inf: bool = False
) -> None:
    bad = torch.isnan(t)
    if not allow_pos_inf:
        bad = bad | (t == math.inf)
    if not allow_neg_inf:
        bad = bad | (t == -math.inf)
    if bool(bad.any()):
        raise ValueError(f"{name} must be finite, found {int(bad.sum())} non-finite value(s)")


def _check_scalar(name: str, v: object, positive: bool, upper: float | None = None) -> float:
    try:
        x = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number, got {type(v).__name__}") from exc
    if not math.isfinite(x) or (x <= 0 if positive else x < 0):
        sign = "positive" if positive else "non-negative"
        raise ValueError(f"{name} must be finite and {sign}, got {x!r}")
    if upper is not None and x > upper:
        raise ValueError(f"{name} must be at most {upper}, got {x!r}")
    return x


def _validate(p: TrajectoryWeightsProblem) -> dict:
    parts = p.particles
    if not isinstance(parts, (list, tuple)) or len(parts) == 0:
        raise ValueError("particles must be a non-empty list of (S, N_i, d) tensors")
    A = len(parts)
    x0 = _check_tensor("particles[0]", parts[0], (None, None, None), "(S, N_i, d)")
    if x0.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"particles[0] must be float32 or float64, got {x0.dtype}")
    dtype, device = x0.dtype, x0.device
    S, d = x0.shape[0], x0.shape[2]
    if S < 1 or d < 1:
        raise ValueError(f"particles[0] must have S >= 1 and d >= 1, got {tuple(x0.shape)}")
    Ns = []
    for i, x in enumerate(parts):
        _check_tensor(f"particles[{i}]", x, (S, None, d), "(S, N_i, d)")
        if x.dtype != dtype or x.device != device:
            raise ValueError(
                f"particles[{i}] must share dtype/device {dtype}/{device} of particles[0], "
                f"got {x.dtype}/{x.device}"
            )
        if x.shape[1] < 1:
            raise ValueError(f"particles[{i}] must hold at least one particle")
        _check_values(f"particles[{i}]", x)
        Ns.append(x.shape[1])

    def _list(name: str, v: object) -> list:
        if not isinstance(v, (list, tuple)) or len(v) != A:
            raise ValueError(f"{name} must be a list with one entry per agent ({A})")
        return list(v)

    log_ref = []
    for i, lr in enumerate(_list("log_ref", p.log_ref)):
        t = _check_tensor(f"log_ref[{i}]", lr, (Ns[i],), "(N_i,)").to(dtype)
        _check_values(f"log_ref[{i}]", t, allow_neg_inf=True)
        if not bool(torch.isfinite(t).any()):
            raise ValueError(f"log_ref[{i}] must have at least one finite entry")
        lse = float(torch.logsumexp(t.double(), 0))
        if abs(lse) > 1e-3:
            raise ValueError(f"log_ref[{i}] must be normalised (logsumexp 0), got {lse:.3g}")
        log_ref.append(t)
    bws = []
    for i, h in enumerate(_list("bandwidth", p.bandwidth)):
        t = _check_tensor(f"bandwidth[{i}]", h, (S,), "(S,)").to(dtype)
        _check_values(f"bandwidth[{i}]", t)
        if bool((t <= 0).any()):
            raise ValueError(f"bandwidth[{i}] must be positive, got min {float(t.min()):.3g}")
        bws.append(t)
    free = [bool(f) for f in _list("free", p.free)]
    pairs = p.pairs
    if not isinstance(pairs, (list, tuple)):
        raise ValueError("pairs must be a list of (i, j) tuples")
    seen = set()
    for k, pr in enumerate(pairs):
        try:
            i, j = (int(pr[0]), int(pr[1]))
            ok = len(pr) == 2
        except (TypeError, ValueError, IndexError):
            ok = False
        if not ok or not (0 <= i < j < A):
            raise ValueError(f"pairs[{k}] must be (i, j) with 0 <= i < j < {A}, got {pr!r}")
        if (i, j) in seen:
            raise ValueError(f"pairs[{k}] = {(i, j)} is repeated")
        if not (free[i] or free[j]):
            raise ValueError(f"pairs[{k}] = {(i, j)} must involve at least one free agent")
        seen.add((i, j))
    P = len(pairs)
    lb = p.log_bounds
    if not isinstance(lb, Tensor):
        raise ValueError(f"log_bounds must be a torch.Tensor, got {type(lb).__name__}")
    lb = _check_tensor("log_bounds", lb.to(device), (P, S), "(n_pairs, S)").to(dtype)
    _check_values("log_bounds", lb, allow_pos_inf=True)
    extra = _check_scalar("extra_var", p.extra_var, positive=False)
    pwall = _check_scalar("max_wall_mass", p.max_wall_mass, positive=True)
    weight = _check_scalar("weight", p.weight, positive=True)
    walls: list[Tensor | None] = [None] * A
    if p.wall_mass is not None:
        for i, m in enumerate(_list("wall_mass", p.wall_mass)):
            if m is None:
                continue
            t = _check_tensor(f"wall_mass[{i}]", m, (S, Ns[i]), "(S, N_i)").to(dtype)
            _check_values(f"wall_mass[{i}]", t)
            if bool(((t < 0) | (t > 1)).any()):
                raise ValueError(f"wall_mass[{i}] must lie in [0, 1]")
            walls[i] = t
    inits = []
    src = log_ref if p.log_init is None else _list("log_init", p.log_init)
    for i, li in enumerate(src):
        t = _check_tensor(f"log_init[{i}]", li, (Ns[i],), "(N_i,)").to(dtype)
        _check_values(f"log_init[{i}]", t, allow_neg_inf=True)
        if not bool(torch.isfinite(t).any()):
            raise ValueError(f"log_init[{i}] must have at least one finite entry")
        inits.append(t - torch.logsumexp(t, 0))
    return dict(
        A=A,
        S=S,
        d=d,
        Ns=Ns,
        dtype=dtype,
        device=device,
        particles=list(parts),
        log_ref=log_ref,
        bandwidth=bws,
        free=free,
        pairs=[(int(a), int(b)) for a, b in pairs],
        log_bounds=lb,
        extra=extra,
        pwall=pwall,
        weight=weight,
        walls=walls,
        inits=inits,
    )


# --------------------------------------------------------------------------- dual solver


class _BlockScan(NamedTuple):
    """What one compiled sweep gives of ``B`` free-free blocks (``build_scan`` in
    :func:`solve_trajectory_weights`)."""

    K: Tensor  # (B, Nmax, Nmax) the tables K~, in the problem's dtype
    kmax: Tensor  # (B,) float64, each table's largest entry
    kmin: Tensor  # (B,) float64, its smallest on the supports of both agents
    c: Tensor  # (B, Nmax) float64, K~ w_j
    d: Tensor  # (B, Nmax) float64, K~^T w_i
    s: Tensor  # (B,) float64, the overlaps w_i^T K~ w_j


def _lam_field(ga: Tensor, gv: Tensor, lam: Tensor, F: int) -> Tensor:
    """``sum_e lam_e g_{e,i}`` ``(F, Nmax)`` from per-constraint fields on their agents."""
    N = gv.shape[2]
    out = torch.zeros(F + 1, N, dtype=gv.dtype, device=gv.device)
    if ga.shape[0]:
        out.index_add_(0, ga.reshape(-1), (gv * lam[:, None, None]).reshape(-1, N))
    return out[:F]


def _apply(ga: Tensor, gv: Tensor, w: Tensor) -> Tensor:
    """``sum_i g_{e,i} . w_i`` ``(E,)`` for weights ``w`` ``(F, Nmax)``."""
    wp = torch.cat([w, w.new_zeros(1, w.shape[1])])
    return (gv * wp[ga]).sum((1, 2))


#: at most this many Newton solves per step of the trajectory dual's inner ascent, each
#: without the zero multipliers the previous one would have pushed below their bound
_BOUND_ROUNDS = 8
#: Newton steps of one subproblem dual
_MAX_NEWTON = 60


class _Dual:
    """Dual of the linearised, proximal subproblem over the free agents (float64).

    Every constraint ``e`` has a field on at most two free agents: ``ga`` ``(E, 2)`` holds
    their indices (``F``: no agent), ``gv`` ``(E, 2, Nmax)`` the fields; ``rho`` ``(E,)`` the
    right-hand sides, ``base`` ``(F, Nmax)`` the logits ``log r + tau log w`` (``-inf`` off
    support).

    **An infeasibility certificate.** The primal objective ``sum_i [KL(w_i' || r_i) + tau
    KL(w_i' || w_i)]`` is convex on the simplices, so its largest value is at a vertex,
    ``-base_{i,n}``: every feasible point, the optimum included, has an objective at most
    ``cap = sum_i max_n (-base_{i,n})`` (over the supports). By weak duality a feasible
    subproblem has ``D(lambda) <= cap`` for every ``lambda >= 0``; an ascent that passes
    ``cap`` proves that no weights meet the linear constraints (:attr:`certified`).
    """

    def __init__(self, ga: Tensor, gv: Tensor, rho: Tensor, base: Tensor, tau: float) -> None:
        self.ga, self.gv, self.rho, self.base, self.t1 = ga, gv, rho, base, 1.0 + tau
        self.F, self.Nmax = base.shape
        finite = torch.isfinite(base)
        self.cap = float(-base.masked_fill(~finite, math.inf).amin(1).sum()) if self.F else 0.0
        self.certified = False  # whether the last solve proved the subproblem infeasible

    def evaluate(self, lam: Tensor) -> tuple[float, Tensor, Tensor, Tensor]:
        """``D(lambda)``, ``grad D`` ``(E,)``, ``log w'`` and ``w'`` ``(F, Nmax)``."""
        logits = (self.base - _lam_field(self.ga, self.gv, lam, self.F)).div_(self.t1)
        lse = torch.logsumexp(logits, 1)
        logw = logits.sub_(lse[:, None])
        w = torch.exp(logw)
        D = float(-self.t1 * lse.sum() - lam @ self.rho)
        grad = _apply(self.ga, self.gv, w) - self.rho
        return D, grad, logw, w

    def hessian(self, idx: Tensor, w: Tensor) -> Tensor:
        """``-hess D`` on the constraints ``idx``: ``sum_i Cov_{w_i'}(g_e, g_f) / (1 + tau)``."""
        F, N = self.F, self.Nmax
        n = idx.numel()
        ga, gv = self.ga[idx], self.gv[idx]
        Gd = torch.zeros(n, F + 1, N, dtype=gv.dtype, device=gv.device)
        ar = torch.arange(n, device=gv.device)
        Gd.index_put_((ar, ga[:, 0]), gv[:, 0], accumulate=True)
        Gd.index_put_((ar, ga[:, 1]), gv[:, 1], accumulate=True)
        GF = Gd[:, :F].reshape(n, F * N)
        mu = (Gd[:, :F] * w).sum(-1)  # (n, F)
        return ((GF * w.reshape(-1)) @ GF.T - mu @ mu.T) / self.t1

    def _newton_step(self, idx: Tensor, lam: Tensor, g: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        """The Newton step ``(-hess D)^{-1} grad D`` on the constraints ``idx`` (shifted until
        the curvature factorises), with the multipliers at zero whose step would leave the
        bound dropped from ``idx`` and the step solved again: their clamp would otherwise
        turn the step into one along which ``D`` need not rise (at most ``_BOUND_ROUNDS``
        solves). Returns ``idx`` and the step on it, of the same length."""
        for rounds_left in range(_BOUND_ROUNDS - 1, -1, -1):
            C = self.hessian(idx, w)
            nu = 1e-10 * float(C.diagonal().max()) + 1e-14
            C.diagonal().add_(nu)
            L, info = torch.linalg.cholesky_ex(C)
            while int(info) != 0:
                nu *= 100.0
                C.diagonal().add_(nu)
                L, info = torch.linalg.cholesky_ex(C)
            step = torch.cholesky_solve(g[idx, None], L).squeeze(1)
            leaves = (lam[idx] <= 0) & (step < 0)
            if not rounds_left or not bool(leaves.any()) or bool(leaves.all()):
                break
            idx = idx[~leaves]
        return idx, step

    def _ascend(self, lam: Tensor, D: float, g: Tensor, idx: Tensor, step: Tensor):
        """Backtracking (30 halvings) along ``step`` on the constraints ``idx``, the
        multipliers clamped to ``[0, _LAM_CAP]``, until ``D`` rises by the Armijo fraction
        ``1e-4`` of the first-order gain (or falls by no more than ``1e-12 |D|``). Returns
        the new multipliers and their :meth:`evaluate`, or ``None``."""
        alpha = 1.0
        lam_i = lam[idx]
        for _ in range(30):
            new = lam.clone()
            new[idx] = (lam_i + alpha * step).clamp_(0.0, _LAM_CAP)
            Dn, gn, logwn, wn = self.evaluate(new)
            gain = float(g @ (new - lam))
            if Dn >= D + 1e-4 * max(gain, 0.0) and Dn >= D - 1e-12 * abs(D):
                return new, Dn, gn, logwn, wn
            alpha *= 0.5
        return None

    def solve(self, lam: Tensor, dtol: float, max_newton: int = _MAX_NEWTON
              ) -> tuple[Tensor, Tensor, int]:
        """Projected Newton ascent from ``lam``; returns ``lambda``, ``log w'``, iterations
        (and sets :attr:`certified`)."""
        self.certified = False
        D, g, logw, w = self.evaluate(lam)
        it = 0
        for it in range(1, max_newton + 1):  # noqa: B007
            pg = torch.where(lam > 0, g, g.clamp_min(0.0))
            if float(pg.abs().max()) <= dtol:
                break
            free = ((lam > 0) | (g > 0)).nonzero().squeeze(1)
            if not free.numel():  # a non-finite gradient (overflowing ratios): no step
                break
            # the Newton step, then (where no step length of it ascends) the projected
            # gradient scaled by the curvature's diagonal
            found = self._ascend(lam, D, g, *self._newton_step(free, lam, g, w))
            if found is None:
                diag = self.hessian(free, w).diagonal()
                step = g[free] / diag.clamp_min(1e-12 * float(diag.max()) + 1e-300)
                found = self._ascend(lam, D, g, free, step)
            if found is None:
                break
            new, Dn, gn, logwn, wn = found
            moved = float((new - lam).abs().max())
            lam, D, g, logw, w = new, Dn, gn, logwn, wn
            if D > self.cap + 1e-9 * (1.0 + abs(self.cap)):  # (weak duality: infeasible)
                self.certified = True
                break
            if moved <= 1e-12 * (1.0 + float(lam.abs().max())):
                break
        return lam, logw, it


class _DualSolution(NamedTuple):
    """A subproblem dual's solution (:func:`_solve_dual`)."""

    lam: Tensor  # (E,) float64, the multipliers
    log_w: Tensor  # (F, Nmax) float64, the subproblem's weights log w'(lam)
    newton: int  # projected Newton steps taken
    certified: bool  # whether the ascent proved the subproblem infeasible


def _solve_dual(ga: Tensor, gv: Tensor, rho: Tensor, base: Tensor, tau: float, lam: Tensor,
                dtol: float, compiled: ModuleType | None) -> _DualSolution:
    """``_Dual(ga, gv, rho, base, tau).solve(lam, dtol)``: the multipliers, ``log w'``, the
    Newton steps and whether the subproblem was proved infeasible; in one call of the
    compiled twin (:mod:`~ergodic_dso.solvers._trajectory_dual_numba`) where ``compiled`` is
    given (the CPU, float64 throughout)."""
    if compiled is None:
        dual = _Dual(ga, gv, rho, base, tau)
        return _DualSolution(*dual.solve(lam, dtol), dual.certified)
    lam_n, lwf_n, nit, certified = compiled.dual_solve(
        ga.numpy(), gv.numpy(), rho.numpy(), base.numpy(), 1.0 + tau, lam.numpy(), dtol,
        _MAX_NEWTON, _LAM_CAP, _BOUND_ROUNDS)
    return _DualSolution(torch.from_numpy(lam_n), torch.from_numpy(lwf_n), int(nit),
                         bool(certified))


def dual_backend(backend: str, device: torch.device) -> ModuleType | None:
    """The compiled kernels of this solver (:mod:`~ergodic_dso.solvers.
    _trajectory_dual_numba`) for a solve on ``device`` with ``backend`` (``"auto"``: where
    numba is installed and the device is the CPU; ``"numba"``: always, a ``ValueError``
    without numba or off the CPU; ``"torch"``: never), or ``None`` (tensor operations)."""
    return kernel_module(backend, device, _kernels)


def _kernels() -> ModuleType | None:
    """The compiled twins (:mod:`~ergodic_dso.solvers._trajectory_dual_numba`), ``None``
    without numba."""
    return optional_module("ergodic_dso.solvers._trajectory_dual_numba")


# --------------------------------------------------------------------------- acceleration


class _Anderson:
    """Anderson acceleration (type II) of the SCP map ``x -> Phi(x)`` on free log-weights.

    Residuals ``f = (Phi(x) - x) sqrt(w')`` (the log-weight change in the Fisher metric, so that
    particles of negligible weight do not steer the extrapolation); the next iterate is
    ``Phi(x_k) - sum_j gamma_j Delta Phi_j`` with ``gamma`` the regularised least-squares fit
    of ``f_k`` by the residual differences. Restarted when the residual grows.
    """

    def __init__(self, support: Tensor, memory: int) -> None:
        self.sup, self.m = support, memory
        self.reset()

    def reset(self) -> None:
        self.G: list[Tensor] = []
        self.F: list[Tensor] = []
        self.best = math.inf

    def step(self, x: Tensor, g: Tensor) -> tuple[Tensor, float]:
        sup = self.sup
        gz = torch.where(sup, g, torch.zeros_like(g))
        xz = torch.where(sup, x, torch.zeros_like(x))
        f = ((gz - xz) * torch.exp(0.5 * gz)).masked_fill(~sup, 0.0).reshape(-1)
        fn = float(f.norm())
        if fn > 2.0 * self.best:
            self.reset()
        self.best = min(self.best, fn)
        self.G.append(gz.reshape(-1))
        self.F.append(f)
        if len(self.F) > self.m + 1:
            self.G.pop(0)
            self.F.pop(0)
        if len(self.F) < 2:
            return g, fn
        Fm = torch.stack(self.F)
        Gm = torch.stack(self.G)
        dF = Fm[1:] - Fm[:-1]  # (k, n)
        dG = Gm[1:] - Gm[:-1]
        M = dF @ dF.T
        M.diagonal().add_(1e-10 * float(M.diagonal().max()) + 1e-300)
        gamma = torch.linalg.solve(M, dF @ f)
        step = -(gamma @ dG).view_as(g).clamp(-_AA_CLAMP, _AA_CLAMP)
        new = torch.where(sup, g + step, torch.full_like(g, -math.inf))
        return new - torch.logsumexp(new, 1, keepdim=True), fn


# --------------------------------------------------------------------------- main solver


def _kl(logw: Tensor, logr: Tensor) -> float:
    """``KL(w || r)`` for log-weight rows (``0 log 0 = 0``), summed over rows."""
    w = torch.exp(logw)
    terms = torch.where(w > 0, w * (logw - logr), torch.zeros_like(w))
    return float(terms.sum())


def solve_trajectory_weights(
    problem: TrajectoryWeightsProblem,
    tol: float = 1e-2,
    max_iter: int = 200,
    *,
    gtol: float = 1e-3,
    backend: str = "auto",
) -> TrajectoryWeightsResult:
    """Solve the shared-weight coupling problem (module docstring) by SCP with an exact dual.

    Parameters
    ----------
    problem : :class:`TrajectoryWeightsProblem`.
    tol : allowed relative violation, ``value / bound - 1 <= tol``.
    max_iter : maximum outer iterations.
    gtol : KKT tolerance: ``||w_i - w_i^*(lambda)||_1`` and ``lambda_e * slack_e`` (per unit
        ``weight``) at most ``gtol``.
    backend : ``"auto"`` (default), ``"numba"`` or ``"torch"``: where the table sweeps and
        the subproblem duals run (:func:`dual_backend`; the compiled twins on the CPU where
        numba is installed).

    Returns
    -------
    :class:`TrajectoryWeightsResult`.
    """
    tol = _check_scalar("tol", tol, positive=True)
    gtol = _check_scalar("gtol", gtol, positive=True)
    if not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    v = _validate(problem)
    A, S, d, Ns = v["A"], v["S"], v["d"], v["Ns"]
    dtype, device = v["dtype"], v["device"]
    compiled = dual_backend(backend, device)
    free = v["free"]
    pairs = v["pairs"]
    P = len(pairs)
    Nmax = max(Ns)
    f64 = torch.float64
    ninf = -math.inf

    # ---- padded layout: positions (A, S, Nmax, d), supports (A, Nmax), log-weights (A, Nmax)
    pos = torch.zeros(A, S, Nmax, d, dtype=dtype, device=device)
    logr = torch.full((A, Nmax), ninf, dtype=f64, device=device)
    logw = torch.full((A, Nmax), ninf, dtype=f64, device=device)
    for i in range(A):
        x = v["particles"][i]
        pos[i, :, : Ns[i]] = x
        pos[i, :, Ns[i] :] = x[:, :1]  # finite filler, masked out
        logr[i, : Ns[i]] = v["log_ref"][i].to(f64)
        li = v["inits"][i].to(f64)
        if free[i]:
            lr = logr[i, : Ns[i]]
            li = torch.logaddexp(li + math.log1p(-_MIX), lr + math.log(_MIX))
            li = torch.where(torch.isfinite(lr), li, torch.full_like(li, ninf))
            li = li - torch.logsumexp(li, 0)
        logw[i, : Ns[i]] = li
    support = torch.where(
        torch.tensor(free, device=device)[:, None], torch.isfinite(logr), torch.isfinite(logw)
    )
    h2 = torch.stack(v["bandwidth"]) ** 2  # (A, S)
    lb = v["log_bounds"]
    fidx = [i for i in range(A) if free[i]]
    Fn = len(fidx)

    # ---- pair blocks: bounding-box bound on the largest table entry (ratio units, log)
    overlaps = torch.zeros(P, S, dtype=f64, device=device)
    exact = torch.zeros(P, S, dtype=torch.bool, device=device)
    infeasible = False
    freet = torch.tensor(free, dtype=torch.bool, device=device)
    floor = _EXP_FLOOR[dtype]
    full_support = bool(support.all())
    ff_tables: list[Tensor] = []  # hot blocks of two free agents: tables (B, Nmax, Nmax)
    ff_idx: list[Tensor] = []  # ... their (pair, s)
    cold_parts: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []  # cold: (pair, s), c0, d0, s0
    fx_idx: list[Tensor] = []  # hot blocks with a fixed partner: (pair, s)
    fx_agent: list[Tensor] = []  # ... the free agent
    fx_vecs: list[Tensor] = []  # ... the field c (B, Nmax), float64
    pi = pj = var = lconst = None
    if P > 0:
        pi = torch.tensor([a for a, _ in pairs], device=device)
        pj = torch.tensor([b for _, b in pairs], device=device)
        lo = torch.stack([x.amin(1) for x in v["particles"]])  # (A, S, d)
        hi = torch.stack([x.amax(1) for x in v["particles"]])
        gap = torch.maximum(lo[pj] - hi[pi], lo[pi] - hi[pj]).clamp_min(0.0)
        gap2 = (gap * gap).sum(-1)  # (P, S)
        var = h2[pi] + h2[pj] + v["extra"]  # (P, S)
        lconst = -0.5 * d * torch.log(2 * math.pi * var) - lb  # log max of K~ at distance 0
        lub = lconst - 0.5 * gap2 / var
        overlaps = torch.exp(lub.to(f64)).clamp_max(1.0)

    def augmented(blk: Tensor) -> tuple[Tensor, Tensor]:
        """The augmented coordinates ``xa (B, Nmax, d + 2)``, ``ya (B, d + 2, Nmax)`` of the
        blocks ``blk`` ``(B, 2)`` (pair, s): ``log K~[n, m] = xa[n] . ya[:, m]``, centred on
        the block (so that the expansion of the squared distance loses no precision),
        ``-inf`` off the supports."""
        bp, bs = blk[:, 0], blk[:, 1]
        bi, bj = pi[bp], pj[bp]
        xi, xj = pos[bi, bs], pos[bj, bs]  # (B, Nmax, d)
        cen = 0.5 * (xi.mean(1, keepdim=True) + xj.mean(1, keepdim=True))
        xi, xj = xi - cen, xj - cen
        hv = (0.5 / var[bp, bs])[:, None]  # (B, 1)
        B = blk.shape[0]
        xa = torch.empty(B, Nmax, d + 2, dtype=dtype, device=device)
        ya = torch.empty(B, d + 2, Nmax, dtype=dtype, device=device)
        xa[:, :, :d] = xi * (2.0 * hv)[:, :, None]
        xa[:, :, d] = lconst[bp, bs][:, None] - hv * (xi * xi).sum(-1)
        xa[:, :, d + 1] = 1.0
        ya[:, :d] = xj.transpose(1, 2)
        ya[:, d] = 1.0
        ya[:, d + 1] = -hv * (xj * xj).sum(-1)
        if not full_support:
            xa[:, :, d].masked_fill_(~support[bi], ninf)
            ya[:, d + 1].masked_fill_(~support[bj], ninf)
        return xa, ya

    def build(blk: Tensor) -> Tensor:
        """Tables ``K~`` ``(B, Nmax, Nmax)`` of the blocks ``blk`` ``(B, 2)`` (pair, s): one
        batched product of the augmented coordinates gives the exponent; entries below
        ``exp(floor)`` and off the supports are exact zeros."""
        K = torch.bmm(*augmented(blk))
        # entries that would be subnormal (slow arithmetic) are negligible: exact zeros
        torch.nn.functional.threshold_(K, floor, ninf)
        return K.exp_()

    def flushed(lw: Tensor, dt: torch.dtype = dtype) -> Tensor:
        """Weights in ``dt`` (the tables' dtype), those below ``exp(floor)`` flushed to 0."""
        wt = torch.exp(lw.clamp_min(floor - 1.0)).to(dt)
        return wt.masked_fill_(lw < floor, 0.0)

    def fields(K: Tensor, blk: Tensor, lw: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``c = K~ w_j``, ``d = K~^T w_i`` (float64) and ``s = w_i^T K~ w_j`` of blocks."""
        bi, bj = pi[blk[:, 0]], pj[blk[:, 0]]
        wt = flushed(lw)
        c = torch.bmm(K, wt[bj][:, :, None]).squeeze(2).to(f64)
        dd = torch.bmm(wt[bi][:, None, :], K).squeeze(1).to(f64)
        return c, dd, overlap(c, dd, blk, lw)

    def overlap(c: Tensor, dd: Tensor, blk: Tensor, lw: Tensor) -> Tensor:
        """``s = w_i^T K~ w_j`` of blocks from their fields (the mean of both sides)."""
        bi, bj = pi[blk[:, 0]], pj[blk[:, 0]]
        return 0.5 * ((c * torch.exp(lw[bi])).sum(1) + (dd * torch.exp(lw[bj])).sum(1))

    def build_scan(blk: Tensor, lw: Tensor) -> _BlockScan:
        """The tables of ``blk``, their largest entries, their smallest on the supports,
        and their fields and overlaps at ``lw`` (:func:`fields`): in one compiled sweep per
        table where ``compiled`` is given (the CPU with numba), else :func:`build`, two
        reductions and :func:`fields`."""
        bi, bj = pi[blk[:, 0]], pj[blk[:, 0]]
        if compiled is None:
            K = build(blk)
            if full_support:
                kmin = K.amin((1, 2))
            else:
                mask = support[bi][:, :, None] & support[bj][:, None, :]
                kmin = K.masked_fill(~mask, math.inf).amin((1, 2))
            return _BlockScan(K, K.amax((1, 2)).to(f64), kmin.to(f64), *fields(K, blk, lw))
        xa, ya = augmented(blk)
        B = blk.shape[0]
        K = torch.empty(B, Nmax, Nmax, dtype=dtype, device=device)
        kmax = torch.empty(B, dtype=f64)
        kmin = torch.empty(B, dtype=f64)
        c = torch.empty(B, Nmax, dtype=f64)
        dd = torch.empty(B, Nmax, dtype=f64)
        wt = flushed(lw, f64)
        compiled.build_blocks(xa.numpy(), ya.numpy(), floor, wt[bi].numpy(), wt[bj].numpy(),
                              support[bi].numpy(), support[bj].numpy(), K.numpy(),
                              kmax.numpy(), kmin.numpy(), c.numpy(), dd.numpy())
        return _BlockScan(K, kmax, kmin, c, dd, overlap(c, dd, blk, lw))

    if P > 0:
        cand = (lub > 0).nonzero()
        both_c = freet[pi[cand[:, 0]]] & freet[pj[cand[:, 0]]]
        chunk = max(1, _CHUNK // (Nmax * Nmax))
        # two free agents: keep the table when its largest entry exceeds the bound; a block
        # whose overlap at the start is below _HOT of its bound is cold (fields kept only)
        cff = cand[both_c]
        for c0 in range(0, cff.shape[0], chunk):
            blk = cff[c0 : c0 + chunk]
            bp, bs = blk[:, 0], blk[:, 1]
            K, kmax, kmin, c, dd, s = build_scan(blk, logw)
            if bool((kmin > 1.0).any()):
                infeasible = True
            keep = kmax > 1.0
            drop = ~keep
            overlaps[bp[drop], bs[drop]] = kmax[drop].clamp_max(1.0)
            if not bool(keep.any()):
                continue
            if not bool(keep.all()):
                K, blk, c, dd, s = K[keep], blk[keep], c[keep], dd[keep], s[keep]
            hot = s >= _HOT
            if bool(hot.all()):
                ff_tables.append(K)
                ff_idx.append(blk)
            else:
                ff_tables.append(K[hot])
                ff_idx.append(blk[hot])
                cold = ~hot
                cold_parts.append((blk[cold], c[cold], dd[cold], s[cold]))
        # a fixed partner: reduce the table to the field c = K~ w_fixed on the free agent
        wexp = torch.exp(logw).to(dtype)
        cfx = cand[~both_c]
        for c0 in range(0, cfx.shape[0], chunk):
            blk = cfx[c0 : c0 + chunk]
            bp, bs = blk[:, 0], blk[:, 1]
            bi, bj = pi[bp], pj[bp]
            K = build(blk)
            for sel, trans in ((freet[bi], False), (freet[bj], True)):
                if not bool(sel.any()):
                    continue
                Ks = K[sel]
                if trans:  # free agent j, fixed i: c = K~^T w_i
                    fa, wo = bj[sel], wexp[bi[sel]]
                    vec = torch.bmm(wo[:, None, :], Ks).squeeze(1)
                else:
                    fa, wo = bi[sel], wexp[bj[sel]]
                    vec = torch.bmm(Ks, wo[:, :, None]).squeeze(2)
                vec = vec.to(f64)
                sup = support[fa]
                vmin = vec.masked_fill(~sup, math.inf).amin(1)
                vmax = vec.masked_fill(~sup, ninf).amax(1)
                if bool((vmin > 1.0).any()):
                    infeasible = True
                hot = vmax > 1.0
                fx_idx.append(blk[sel][hot])
                fx_agent.append(fa[hot])
                fx_vecs.append(vec[hot])
                cold = ~hot
                cb = blk[sel][cold]
                overlaps[cb[:, 0], cb[:, 1]] = (vec[cold] * torch.exp(logw[fa[cold]])).sum(1)
                exact[cb[:, 0], cb[:, 1]] = True

    # ---- walls (constraints of the free agents; reported for every agent with walls)
    has_walls = any(m is not None for m in v["walls"])
    wall_tab = torch.zeros(A, S, Nmax, dtype=f64, device=device)
    wall_agent: list[int] = []
    wall_step: list[int] = []
    for i in range(A):
        m = v["walls"][i]
        if m is None:
            continue
        mt = m.to(f64) / v["pwall"]
        wall_tab[i, :, : Ns[i]] = mt
        if not free[i]:
            continue
        ms = mt[:, support[i, : Ns[i]]]
        if bool((ms.amin(1) > 1.0).any()):
            infeasible = True
        hot_s = (ms.amax(1) > 1.0).nonzero().squeeze(1).tolist()
        wall_agent += [i] * len(hot_s)
        wall_step += hot_s

    def _cat(xs: list[Tensor], shape: tuple[int, ...], dt: torch.dtype) -> Tensor:
        return torch.cat(xs) if xs else torch.zeros(shape, dtype=dt, device=device)

    fmap = torch.full((A,), -1, dtype=torch.long, device=device)
    fmap[torch.tensor(fidx, dtype=torch.long, device=device)] = torch.arange(Fn, device=device)
    fl = torch.tensor(fidx, dtype=torch.long, device=device)
    logr_f = logr[fl] if Fn else logr[:0]
    Fp = max(Fn, 1)  # the agent index of "no agent" in the sparse fields

    # the constraints with a fixed partner and the walls: fields that do not change
    fx_ps = _cat(fx_idx, (0, 2), torch.long)
    fx_f = _cat(fx_agent, (0,), torch.long)
    fx_c = _cat(fx_vecs, (0, Nmax), f64)
    Efx, Ew = fx_ps.shape[0], len(wall_agent)
    wa = torch.tensor(wall_agent, dtype=torch.long, device=device)
    ws_ = torch.tensor(wall_step, dtype=torch.long, device=device)
    lin_a = torch.cat([fmap[fx_f], fmap[wa]])
    lin_ga = torch.stack([lin_a, torch.full_like(lin_a, Fp)], 1)
    lin_gv = torch.zeros(Efx + Ew, 2, Nmax, dtype=f64, device=device)
    lin_gv[:Efx, 0] = fx_c
    if Ew:
        lin_gv[Efx:, 0] = wall_tab[wa, ws_]

    # the iterated free-free blocks (tables and fields) and the cold ones (fields only)
    st = dict(
        K=_cat(ff_tables, (0, Nmax, Nmax), dtype),
        ps=_cat(ff_idx, (0, 2), torch.long),
        cold_ps=_cat([c[0] for c in cold_parts], (0, 2), torch.long),
        cold_c=_cat([c[1] for c in cold_parts], (0, Nmax), f64),
        cold_d=_cat([c[2] for c in cold_parts], (0, Nmax), f64),
        cold_ub=_cat([c[3] for c in cold_parts], (0,), f64),
        promoted=0,
        rebuilt=0,
    )
    del ff_tables, cold_parts
    cps0 = st["cold_ps"]
    if P > 0:  # the log-weights where the cold fields were taken (0 off the supports)
        lw_sup = logw.masked_fill(~support, 0.0)
        st["cold_lwi"], st["cold_lwj"] = lw_sup[pi[cps0[:, 0]]], lw_sup[pj[cps0[:, 0]]]

    def layout() -> None:
        """Index arrays and fields of the iterated constraints (free-free ones first)."""
        K = st["K"]
        st["KT"] = K.transpose(1, 2).contiguous()
        ps = st["ps"]
        Eff = ps.shape[0]
        st["Eff"], st["E"] = Eff, Eff + Efx + Ew
        ffi, ffj = (pi[ps[:, 0]], pj[ps[:, 0]]) if Eff else (ps[:, 0], ps[:, 0])
        st["ffi"], st["ffj"] = ffi, ffj
        ga_ff = torch.stack([fmap[ffi], fmap[ffj]], 1)
        st["ga"] = torch.cat([ga_ff, lin_ga])
        st["gv"] = torch.cat([torch.zeros(Eff, 2, Nmax, dtype=f64, device=device), lin_gv])
        st["rho"] = torch.ones(st["E"], dtype=f64, device=device)

    layout()
    lam = torch.zeros(st["E"], dtype=f64, device=device)

    def values(lw: Tensor) -> Tensor:
        """Constraint values at log-weights ``lw`` (A, Nmax); updates the free-free fields."""
        E, Eff = st["E"], st["Eff"]
        if E == 0:
            return torch.zeros(0, dtype=f64, device=device)
        gv = st["gv"]
        if Eff:
            wt = flushed(lw)
            # (both products as row vector times matrix: the fast form of a batched product)
            gv[:Eff, 0] = torch.bmm(wt[st["ffj"]][:, None, :], st["KT"]).squeeze(1)  # K~ w_j
            gv[:Eff, 1] = torch.bmm(wt[st["ffi"]][:, None, :], st["K"]).squeeze(1)  # K~^T w_i
        vals = _apply(st["ga"], gv, torch.exp(lw[fl]))
        if Eff:
            vals[:Eff] *= 0.5
            st["rho"][:Eff] = 1.0 + vals[:Eff]
        return vals

    def check_cold(lw: Tensor) -> bool:
        """Bound the cold blocks at ``lw``; rebuild those whose bound exceeds _PROMOTE.

        With ``w0`` the weights where a cold block's fields ``c0 = K~ w0_j``, ``d0 = K~^T
        w0_i`` were taken and ``rho_j = max_m w_j,m / w0_j,m``: ``K~ w_j <= rho_j c0``
        entrywise, so ``s <= min(rho_j w_i . c0, rho_i d0 . w_j)``. A rebuilt block joins the
        iteration when its exact overlap is at least _HOT, else its fields are taken anew.
        Returns whether blocks joined.
        """
        cps = st["cold_ps"]
        if cps.shape[0] == 0:
            return False
        ci, cj = pi[cps[:, 0]], pj[cps[:, 0]]
        lwi, lwj = lw[ci], lw[cj]  # -inf off the supports, where the stored ones are 0
        lri = (lwi - st["cold_lwi"]).amax(1)
        lrj = (lwj - st["cold_lwj"]).amax(1)
        ub = torch.minimum(
            torch.exp(lrj) * (torch.exp(lwi) * st["cold_c"]).sum(1),
            torch.exp(lri) * (st["cold_d"] * torch.exp(lwj)).sum(1),
        )
        st["cold_ub"] = ub
        need = (ub > _PROMOTE).nonzero().squeeze(1)
        if need.numel() == 0:
            return False
        st["rebuilt"] += need.numel()
        blk = cps[need]
        sc = build_scan(blk, lw)
        K, c, dd, s = sc.K, sc.c, sc.d, sc.s
        up = s >= _HOT
        stay = need[~up]
        if stay.numel():
            st["cold_c"][stay] = c[~up]
            st["cold_d"][stay] = dd[~up]
            st["cold_ub"][stay] = s[~up]
            lw_sup = lw.masked_fill(~support, 0.0)
            st["cold_lwi"][stay] = lw_sup[ci[stay]]
            st["cold_lwj"][stay] = lw_sup[cj[stay]]
        if not bool(up.any()):
            return False
        go = need[up]
        st["promoted"] += go.numel()
        st["K"] = torch.cat([st["K"], K[up]])
        st["ps"] = torch.cat([st["ps"], blk[up]])
        keep = torch.ones(cps.shape[0], dtype=torch.bool, device=device)
        keep[go] = False
        for k in ("cold_ps", "cold_c", "cold_d", "cold_ub", "cold_lwi", "cold_lwj"):
            st[k] = st[k][keep]
        layout()
        return True

    def stationarity(lw: Tensor, lam_: Tensor, vals: Tensor) -> tuple[float, float]:
        if Fn == 0:
            return 0.0, 0.0
        base = logr_f if st["E"] == 0 else logr_f - _lam_field(st["ga"], st["gv"], lam_, Fp)[:Fn]
        ws = torch.softmax(base, 1)
        res = float((torch.exp(lw[fl]) - ws).abs().sum(1).max())
        comp = float((lam_ * (1.0 - vals).clamp_min(0.0)).max()) if st["E"] else 0.0
        return res, comp

    status = Status.MAX_ITERATIONS
    it = 0
    accel = _Anderson(support[fl] if Fn else support[:0], _AA_MEMORY)
    tau = _TAU0 if st["Eff"] else 0.0
    fnorm = 0.0
    step = math.inf
    vals = values(logw)
    viol = float((vals - 1.0).clamp_min(0.0).max()) if st["E"] else 0.0
    res = comp = 0.0
    best_viol, best_it = viol, 0
    newton_total = 0
    if infeasible:
        status = Status.INFEASIBLE
        res, comp = stationarity(logw, lam, vals)
    else:
        while True:
            res, comp = stationarity(logw, lam, vals)
            if viol <= tol and res <= gtol and comp <= gtol:
                status = Status.CONVERGED
                break
            if it >= max_iter:
                break
            if st["E"] and float(lam.max()) >= 0.99 * _LAM_CAP and viol > tol:
                status = Status.INFEASIBLE
                break
            if viol > tol and (it - best_it > _STALL or step < _STEP_STALL):
                status = Status.INFEASIBLE
                break
            it += 1
            Eff = st["Eff"]
            base = logr_f + tau * logw[fl] if tau > 0 else logr_f.clone()
            dtol = 0.1 * min(tol, gtol * 10) if Eff == 0 else 0.1 * tol
            lam, lwf, nit, certified = _solve_dual(st["ga"], st["gv"], st["rho"], base, tau,
                                                   lam, dtol, compiled)
            newton_total += nit
            if certified:
                # no weights meet the subproblem's constraints: a proof where they are all
                # linear and exact (fixed partners, walls), whatever the cold blocks do; for
                # two free agents the rule the multipliers' cap applied before, reached at
                # once (measured on ETH: going on with the SCP found few more plans and took
                # up to 20 s a call)
                logw = logw.clone()
                logw[fl] = lwf
                vals = values(logw)
                viol = float((vals - 1.0).clamp_min(0.0).max()) if st["E"] else 0.0
                status = Status.INFEASIBLE
                break
            if Eff and _AA_MEMORY > 0:
                lwf, fnorm = accel.step(logw[fl], lwf)
            step = float((torch.exp(lwf) - torch.exp(logw[fl])).abs().sum(1).max())
            logw = logw.clone()
            logw[fl] = lwf
            if check_cold(logw):  # blocks joined: new multipliers (0), a fresh extrapolation
                n_new = st["Eff"] - Eff
                lam = torch.cat([lam[:Eff], lam.new_zeros(n_new), lam[Eff:]])
                accel.reset()
                if tau == 0.0:
                    tau = _TAU0
            vals = values(logw)
            viol = float((vals - 1.0).clamp_min(0.0).max()) if st["E"] else 0.0
            if viol < best_viol * 0.99 or viol <= tol:
                best_viol, best_it = viol, it
    Eff = st["Eff"]
    ff_ps = st["ps"]
    cps = st["cold_ps"]
    if cps.shape[0]:  # bounds of the cold blocks (at most _PROMOTE)
        overlaps[cps[:, 0], cps[:, 1]] = st["cold_ub"].clamp_max(1.0)

    # ---- report
    wf = torch.exp(logw)
    mult = torch.zeros(P, S, dtype=f64, device=device)
    wmult = torch.zeros(A, S, dtype=f64, device=device)
    if Eff:
        overlaps[ff_ps[:, 0], ff_ps[:, 1]] = vals[:Eff]
        exact[ff_ps[:, 0], ff_ps[:, 1]] = True
        mult[ff_ps[:, 0], ff_ps[:, 1]] = lam[:Eff]
    if Efx:
        overlaps[fx_ps[:, 0], fx_ps[:, 1]] = vals[Eff : Eff + Efx]
        exact[fx_ps[:, 0], fx_ps[:, 1]] = True
        mult[fx_ps[:, 0], fx_ps[:, 1]] = lam[Eff : Eff + Efx]
    if Ew:
        wmult[wa, ws_] = lam[Eff + Efx :]
    mult *= v["weight"]
    wmult *= v["weight"]
    wall_ratio = (wall_tab * wf[:, None, :]).sum(-1) if has_walls else None
    pv = (overlaps - 1.0).clamp_min(0.0)
    max_viol = float(pv.max()) if P else 0.0
    if wall_ratio is not None:
        max_viol = max(max_viol, float((wall_ratio - 1.0).clamp_min(0.0).max()))
    objective = v["weight"] * sum(_kl(logw[i, : Ns[i]], logr[i, : Ns[i]]) for i in fidx)
    out_lw = [logw[i, : Ns[i]].to(dtype) for i in range(A)]
    for i in range(A):
        if not free[i]:
            out_lw[i] = v["inits"][i]
    return TrajectoryWeightsResult(
        log_weights=out_lw,
        objective=float(objective),
        max_violation=max_viol,
        overlaps=overlaps.to(dtype),
        wall_ratio=None if wall_ratio is None else wall_ratio.to(dtype),
        iterations=it,
        status=status,
        multipliers=mult.to(dtype),
        wall_multipliers=wmult.to(dtype) if has_walls else None,
        overlap_exact=exact,
        stationarity=res,
        hot_blocks=Eff + Efx,
        info=dict(
            newton=newton_total,
            constraints=st["E"],
            tau=tau,
            complementarity=comp,
            cold_blocks=int(st["cold_ps"].shape[0]),
            promoted=st["promoted"],
            rebuilt=st["rebuilt"],
        ),
    )


def compile_kernels() -> float:
    """Compile the compiled twins of this solver (the table sweep for float32 and float64
    tables, the subproblem dual; :mod:`~ergodic_dso.solvers._trajectory_dual_numba`) now,
    or load them from numba's cache, by solving two small crossings; returns the seconds it
    took (0 without numba)."""
    if _kernels() is None:
        return 0.0
    t0 = time.perf_counter()
    g = torch.Generator().manual_seed(0)
    for dt in (torch.float32, torch.float64):
        x0 = torch.randn(3, 6, 2, generator=g, dtype=torch.float64) * 0.3
        parts = [x0.to(dt), (x0 + 0.1).to(dt)]
        lr = [torch.full((6,), -math.log(6.0), dtype=dt)] * 2
        h = [torch.full((3,), 0.3, dtype=dt)] * 2
        lb = torch.full((1, 3), -1.0, dtype=dt)  # (a bound well under the start's overlap)
        solve_trajectory_weights(
            TrajectoryWeightsProblem(parts, lr, h, [True, True], [(0, 1)], lb), max_iter=3)
    return time.perf_counter() - t0
