"""Exact-dual sequential convex programming for weights-only particle coupling problems.

``solve_dual(problem)`` solves a :class:`~ergodic_dso.CouplingProblem` whose agents are all
particle sets with fixed positions (``optimize`` ``"weights"`` or ``"fixed"``), with
per-step constraints and the importance-weight KL. Steps are independent; at step ``t``

.. math::

    \\min_{w_i \\in \\Delta_N} \\sum_{i\\ free} KL(w_i \\| v_i) \\quad \\text{s.t.} \\quad
    s_{ij} = w_i^\\top \\tilde K_{ij} w_j \\le 1, \\qquad s_i = w_i^\\top \\tilde m_i \\le 1,

with the bounds folded into the tables: ``tilde K_ij[n, m] = N(x_n - y_m; 0, (h_i^2 + h_j^2
+ rho^2) I) / b_ij`` and ``tilde m_i[n] = P(x in W | N(x_n, h_i^2 I)) / p_wall``.

**Algorithm.** A *pass* computes ``c = tilde K w_j`` and ``d = tilde K^T w_i`` for every
stored (pair, step) block in one batched product. At the current weights ``w`` the
bilinear constraints are linearised, ``w_i'.c + d.w_j' - s <= 1``, and the convex subproblem

.. math:: \\min_{w'} \\sum_i KL(w_i' \\| v_i) + \\tau\\, KL(w_i' \\| w_i)
          \\quad \\text{s.t. the linearised constraints}

is solved exactly through its dual. With ``g_{e,i}`` the gradient field of constraint ``e``
on agent ``i`` (``c``, ``d``, a fixed partner's ``tilde K w_j`` or ``tilde m_i``),

.. math:: \\log w_i'(\\lambda) = \\frac{\\log v_i + \\tau \\log w_i - \\sum_e \\lambda_e
          g_{e,i}}{1 + \\tau} - \\log Z_i(\\lambda), \\qquad
          D(\\lambda) = -(1 + \\tau) \\sum_i \\log Z_i(\\lambda) - \\sum_e \\lambda_e r_e

(``r_e = 1 + s_e`` for two free agents, 1 otherwise), a smooth concave function of the
``E`` multipliers of a step, maximised over ``lambda >= 0`` by projected Newton steps
batched over the steps: ``grad D = sum_i E_{w_i'}[g_{e,i}] - r_e`` and ``-hess D = sum_i
Cov_{w_i'}(g_{e,i}, g_{f,i}) / (1 + tau)``, no ``N^2`` work. One multiplier is shared by the
two agents of a pair, so a fixed point is a KKT point of the joint problem (not a Nash
point of per-agent problems).

Where many agents meet, the Jacobian of this iteration has eigenvalues near ``+1`` (slow
progress along the constraints) and below ``-1`` (oscillation): the cross-curvature
``lambda K`` of the Lagrangian, which the linearisation drops. So the next weights are not
``w'`` itself but ``w + u_1 (w' - w) + u_2 p`` (``p`` the previous step) with ``u`` minimising,
per step, a quadratic model of the merit ``sum KL + sum_e lambda_e (s_e - 1) + rho / 2
sum_{e active} (s_e - 1)^2``; every overlap is an exact quadratic in ``u`` because ``K (w' -
w)`` comes from the pass at ``w'`` and ``K p`` from earlier passes, so the step costs no
extra pass (a conjugate-direction acceleration of the SCP steps).

Passes are bounded by memory traffic, so as few tables as possible are read, each once per
pass (both products on a chunk of tables while it sits in cache):

* exact pruning: weights are probability vectors, so ``s_ij <= max_nm tilde K_ij[n, m]``;
  a block whose entries are all at most 1 (by the bounding boxes of the two clouds) can
  never be violated and is not built; its reported violation, 0, is exact. Walls whose
  largest per-particle mass is at most ``p_wall`` likewise;
* blocks with a fixed partner are reduced to the vector ``tilde K w_j`` when built;
* blocks whose overlap at the start is below 0.9 of their bound (by a moment-matched
  Gaussian estimate, then exactly) are *cold*: built once to get their overlap and fields,
  then dropped. ``tilde K w_j <= rho_j tilde K w0_j`` entrywise with ``rho_j = max_m w_j,m /
  w0_j,m`` bounds their overlap without the table; a cold block is rebuilt only when that
  bound exceeds 0.95 (checked every few iterations) or 1 (at the end, for the report), and
  joins the passes if its overlap does;
* a step is *frozen* once it meets ``tol`` and ``gtol``, and from the start if its blocks
  are all cold and its weights start at the reference (its optimum); passes, dual and model
  steps run on the live steps only (their layout is rebuilt when they fall to 0.6 of it
  and the frozen steps hold enough entries to pay for the rebuild).

The tables live in a reusable per-thread workspace (:func:`release_workspace` frees it):
on the CPU, fresh memory of tens of megabytes costs as much in page faults as building
the tables.

References: Boyd & Vandenberghe, *Convex Optimization* (2004), chapter 5 (Lagrange duality,
entropy); Bertsekas, *Projected Newton methods for optimization problems with simple
constraints*, SIAM J. Control Optim. 20 (1982); Nocedal & Wright, *Numerical
Optimization*, 2nd ed., chapters 5 (conjugate directions) and 18 (sequential quadratic
programming).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from types import SimpleNamespace

import torch
from torch import Tensor

from ergodic_dso.distributions.preferences import ParticlePreference, Preference
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.solvers.al import SolveResult

__all__ = ["release_workspace", "solve_dual"]

_NEG = -1e30  # log of a zero weight (finite, so that differences of logs stay finite)
_HOT = 0.9  # blocks starting below this fraction of their bound are only checked
_PROMOTE = 0.95  # a checked block above this fraction joins the passes
_DUAL_REL = 0.03  # dual tolerance relative to the violation (inexact early)
_MIX = 1e-9  # share of the reference mixed into a warm start (keeps its support)
_SHRINK = 0.6  # rebuild the layout when the live steps fall to this fraction of it
_SHRINK_MIN = 4096  # ... and the frozen steps hold this many gradient entries (F S N each)
_GTOL_FLOOR = 0.1  # the stationarity tolerance of a step is at least this share of gtol
_STALL = 8  # iterations a violated step may stay put before it is declared infeasible
_CHECK_EVERY = 4  # outer iterations between checks of the blocks left out of the passes
_CHUNK_BYTES = 1 << 21  # table bytes per chunk of a pass (about the L2 cache)
_EXP_FLOOR = {torch.float32: -87.0, torch.float64: -700.0}  # exp below: (sub)normal, slow


# --------------------------------------------------------------------------- workspace

_local = threading.local()


def _workspace(numel: int, dtype: torch.dtype, device: torch.device, name: str) -> Tensor:
    """A flat buffer of at least ``numel`` elements, reused across solves (per thread)."""
    key = (name, dtype, str(device))
    store = getattr(_local, "buffers", None)
    if store is None:
        store = _local.buffers = {}
    buf = store.get(key)
    if buf is None or buf.numel() < numel:
        store.pop(key, None)
        buf = torch.empty(max(numel, 1), dtype=dtype, device=device)
        store[key] = buf
    return buf[:numel]


def release_workspace() -> None:
    """Free the kernel-table workspace that :func:`solve_dual` keeps in this thread."""
    _local.buffers = {}


# ------------------------------------------------------------------------------ set-up


@dataclass
class _Blocks:
    """Free-free (pair, step) blocks: tables and where they sit (rows ``f * T + t``)."""

    K: Tensor | None  # (n, N, N) tilde K, rows are the first agent's particles
    bi: Tensor  # (n,) row of the first agent
    bj: Tensor  # (n,) row of the second agent
    bt: Tensor  # (n,) step
    bpair: Tensor  # (n,) index into problem.pairs


@dataclass
class _Tables:
    """What one solve needs. ``F`` free agents; weights are ``(F*T, N)``, row ``f*T + t``."""

    free: list[int]
    T: int
    N: int
    wdt: torch.dtype  # working dtype (weights, multipliers, dual)
    kdt: torch.dtype  # kernel tables
    lv: Tensor  # (F*T, N) reference log-weights, _NEG on unusable particles
    usable: Tensor  # (F*T, N) bool
    start: Tensor  # (F*T, N) starting log-weights
    ref_ok: bool  # the reference weights meet every constraint
    hot: _Blocks  # blocks in the passes, in step order
    cold: _Blocks  # blocks only checked
    s_cold: Tensor  # (n_cold,) their overlaps (or upper bounds, see _cold_check)
    cold_alive: Tensor  # (n_cold,) bool, False once moved into the passes
    cold_c0: Tensor  # (n_cold, N) their fields tilde K w_j at the start weights
    cold_d0: Tensor  # (n_cold, N) and tilde K^T w_i
    cold_wi0: Tensor  # (n_cold, N) the reference weights of those fields (first agent)
    cold_wj0: Tensor  # (n_cold, N) (second agent)
    cold_xa: Tensor  # (n_cold, N, d+2) their augmented coordinates (tables not stored)
    cold_ya: Tensor  # (n_cold, d+2, N)
    table: Tensor | None  # (B0, N, N) buffer holding the hot tables at its front
    c0: Tensor  # (nh, N) fields tilde K w_j of the hot blocks at the start
    d0: Tensor  # (nh, N) fields tilde K^T w_i
    cx: Tensor  # (X, N) fixed-partner blocks: the fixed field tilde K w_fixed
    xi: Tensor  # (X,) row of the free agent
    xt: Tensor
    xpair: Tensor
    mw: Tensor  # (W, N) walls that can be violated: per-particle mass / p_wall
    wi: Tensor
    wt: Tensor
    wagent: Tensor  # (W,) agent (problem numbering)
    passes: int  # passes over the tables made while building them


def _check_problem(problem: CouplingProblem) -> None:
    if not isinstance(problem, CouplingProblem):
        raise ValueError(f"problem must be a CouplingProblem, got {type(problem).__name__}")
    if problem.divergence != "kl":
        raise ValueError(
            "solve_dual: problem.divergence must be 'kl' (the importance-weight KL), got "
            f"{problem.divergence!r}"
        )
    if problem.aggregate:
        raise ValueError("solve_dual: problem.aggregate must be False (per-step constraints)")
    if problem.smoothness != 0:
        raise ValueError(
            "solve_dual: problem.smoothness must be 0 (the steps are solved independently), "
            f"got {problem.smoothness}"
        )
    if problem.motion is not None:
        raise ValueError(
            "solve_dual: problem.motion must be None (the steps are solved independently); "
            "plans that are motions use optimize='trajectory-weights' with "
            "method='trajectory-dual'"
        )
    for i, q in enumerate(problem.init):
        if not isinstance(q, ParticlePreference):
            raise ValueError(
                f"solve_dual: problem.init[{i}] must be a ParticlePreference, got "
                f"{type(q).__name__}"
            )
        mode = problem.modes[i]
        if mode not in ("weights", "fixed"):
            raise ValueError(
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
                raise ValueError(
                    f"solve_dual: agent {i} must be reweighted on its reference's particles "
                    "(problem.references[i] holds other particles than problem.init[i])"
                )


def _pad(x: Tensor, n: int, value: float) -> Tensor:
    """Pad axis 1 (the particles of a ``(T, N, ...)`` tensor) to ``n`` with ``value``."""
    k = x.shape[1]
    if k == n:
        return x
    shape = list(x.shape)
    shape[1] = n - k
    return torch.cat([x, x.new_full(shape, value)], 1)


def _wall_mass(x: Tensor, h: Tensor, cells: Tensor) -> Tensor:
    """Mass of ``N(x_n, h^2 I)`` in disjoint boxes ``cells (R, 2, d)``: ``sum_r prod_k
    [Phi((hi - x) / h) - Phi((lo - x) / h)]`` for ``x (T, N, d)``, ``h (T,)``, ``(T, N)``
    (each difference of CDFs on the side of the origin that avoids cancellation)."""
    s = h[:, None, None, None]
    m = x.unsqueeze(-2)
    a = (cells[:, 0] - m) / s
    b = (cells[:, 1] - m) / s
    sign = torch.where(a > 0, -1.0, 1.0).to(a.dtype)
    return (sign * (torch.special.ndtr(sign * b) - torch.special.ndtr(sign * a))).prod(-1).sum(-1)


def _rank_in_group(key: Tensor, groups: int) -> tuple[Tensor, int]:
    """Stable position of every entry among those with the same ``key``, and the largest
    group size."""
    if key.numel() == 0:
        return key.clone(), 0
    order = torch.argsort(key, stable=True)
    counts = torch.bincount(key, minlength=groups)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(key)
    rank[order] = torch.arange(key.numel(), device=key.device) - starts[key[order]]
    return rank, int(counts.max())


def _chunk(N: int, kdt: torch.dtype) -> int:
    """Blocks per chunk of a pass."""
    return max(1, _CHUNK_BYTES // (N * N * (torch.finfo(kdt).bits // 8)))


def _augmented(
    xc: Tensor,
    ia: Tensor,
    ja: Tensor,
    t: Tensor,
    mu: Tensor,
    var: Tensor,
    logc: Tensor,
    kdt: torch.dtype,
) -> tuple[Tensor, Tensor]:
    """Coordinates ``(B, N, d + 2)`` and ``(B, d + 2, N)`` whose product is the exponent
    ``logc - |x_n - y_m|^2 / (2 var)`` of each block.

    With ``x = mu_i + x'``, ``y = mu_j + y'`` (``xc`` the centred particles ``(A, T, d, N)``)
    and ``D = mu_i - mu_j``: ``|x - y|^2 = |x' + D|^2 + |y' - D|^2 - |D|^2 - 2 x'.y'``, so the
    exponent is ``x'/var . y' + a_n + b_m`` with ``a_n = logc - |x'_n + D|^2 / (2 var)`` and
    ``b_m = (|D|^2 - |y'_m - D|^2) / (2 var)``. (The first is a transposed view.)
    """
    B, d, N = ia.numel(), xc.shape[2], xc.shape[3]
    # coordinate-major (B, d, N): elementwise work runs along N (a last axis of d = 2
    # defeats vectorisation)
    xi, xj = xc[ia, t], xc[ja, t]
    D = (mu[ia, t] - mu[ja, t]).unsqueeze(-1)  # (B, d, 1)
    h = (0.5 / var).unsqueeze(-1)  # (B, 1)
    ei, ej = xi + D, xj - D  # |x'|^2 + 2 D.x' + |D|^2 = |x' + D|^2, likewise for y'
    xt = torch.empty(B, d + 2, N, dtype=kdt, device=xc.device)  # xa, transposed
    ya = torch.empty(B, d + 2, N, dtype=kdt, device=xc.device)
    xt[:, :d] = xi * (2.0 * h).unsqueeze(-1)
    xt[:, d] = logc.unsqueeze(-1) - h * sum(ei[:, k] * ei[:, k] for k in range(d))
    xt[:, d + 1] = 1.0
    ya[:, :d] = xj
    ya[:, d] = 1.0
    ya[:, d + 1] = h * ((D * D).sum(1) - sum(ej[:, k] * ej[:, k] for k in range(d)))
    return xt.transpose(1, 2), ya


def _scan(
    xa: Tensor, ya: Tensor, wi: Tensor, wj: Tensor, kdt: torch.dtype, table: Tensor | None
) -> tuple[Tensor, Tensor, Tensor]:
    """Build blocks chunk by chunk and read them while they are in cache.

    ``xa (B, N, d+2)``, ``ya (B, d+2, N)`` augmented coordinates, ``wi, wj (B, k, N)`` the
    weights of the blocks' two agents. Returns ``s (B, k) = w_i^T tilde K w_j``, ``c (B, k,
    N) = tilde K w_j`` and ``d (B, k, N) = tilde K^T w_i``; with ``table (B, N, N)`` the
    blocks are written into it, else built in a scratch buffer and dropped.
    """
    B, N = xa.shape[0], xa.shape[1]
    ch = _chunk(N, kdt)
    floor = _EXP_FLOOR[kdt]
    dev = xa.device
    scratch = None
    if table is None:
        scratch = _workspace(min(ch, B) * N * N, kdt, dev, "scratch").view(-1, N, N)
    k = wj.shape[1]
    c = torch.empty(B, k, N, dtype=kdt, device=dev)
    d = torch.empty(B, k, N, dtype=kdt, device=dev)
    wjk, wik = wj.to(kdt), wi.to(kdt)
    for s0 in range(0, B, ch):
        e = min(B, s0 + ch)
        sc = table[s0:e] if table is not None else scratch[: e - s0]
        torch.bmm(xa[s0:e], ya[s0:e], out=sc)
        sc.clamp_(min=floor).exp_()
        torch.bmm(wjk[s0:e], sc.transpose(1, 2), out=c[s0:e])
        torch.bmm(wik[s0:e], sc, out=d[s0:e])
    return (wik * c).sum(-1), c, d


def _moments(xt: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """Weighted mean ``(..., d)`` and covariance ``(..., d, d)`` of the particles ``xt (...,
    d, N)`` (coordinate-major) with weights ``w (..., N)``."""
    mu = (xt * w.unsqueeze(-2)).sum(-1)
    xc = xt - mu.unsqueeze(-1)
    return mu, (xc * w.unsqueeze(-2)) @ xc.transpose(-1, -2)


def _gauss_overlap(mi, ci, mj, cj, var, logb) -> Tensor:
    """``N(mu_i - mu_j; 0, C_i + C_j + var I) / b``: the overlap of moment-matched
    Gaussians, a cheap estimate of a block's overlap, used only to order the blocks."""
    d = mi.shape[-1]
    eye = torch.eye(d, dtype=mi.dtype, device=mi.device)
    L = torch.linalg.cholesky(ci + cj + var[..., None, None] * eye)
    z = torch.linalg.solve_triangular(L, (mi - mj).unsqueeze(-1), upper=False).squeeze(-1)
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return torch.exp(-0.5 * (d * math.log(2 * math.pi) + logdet + (z * z).sum(-1)) - logb)


def _raise_pair(a: int, b: int, t: int, bound: float) -> None:
    a, b = min(a, b), max(a, b)
    raise ValueError(
        f"solve_dual: infeasible safety bound for agents ({a}, {b}) at step {t}: every pair "
        f"of their particles overlaps more than the bound {bound:.3g}, so no reweighting "
        "can meet it; raise the bound, sample more particles or let positions move"
    )


def _build(
    problem: CouplingProblem, kdt: torch.dtype, wdt: torch.dtype, l0: list[Tensor | None]
) -> _Tables:
    """Check the bounds and build the tables, the fields and the index maps.

    ``l0`` holds starting log-weights per agent (``None``: the problem's init). Geometry
    is computed in float64 whatever the working dtype.
    """
    A, T, d = problem.A, problem.T, problem.d
    dev = problem.device
    gdt = torch.float64
    init = problem.init
    free = problem.free_agents
    F = len(free)
    N = max(q.N for q in init)
    X = torch.stack([_pad(q.particles.detach(), N, 0.0) for q in init]).to(gdt)  # (A,T,N,d)
    h2 = torch.stack([q.bandwidth.detach() ** 2 for q in init]).to(gdt)  # (A, T)
    LW = torch.stack(
        [
            _pad(
                (problem.references[a] if problem.modes[a] != "fixed" else q)
                .log_weights.detach()
                .to(gdt),
                N,
                -math.inf,
            )
            for a, q in enumerate(init)
        ]
    )  # (A, T, N): the references of free agents, the weights of fixed ones
    usable = LW > -math.inf
    first_ok = usable.to(torch.int64).argmax(-1)  # (A, T) a usable particle
    if not bool(usable.all()):
        x0 = torch.gather(X, 2, first_ok[..., None, None].expand(A, T, 1, d))
        X = torch.where(usable.unsqueeze(-1), X, x0)  # unusable particles sit on a usable one
    afree = torch.full((A,), -1, dtype=torch.long, device=dev)
    fidx = torch.tensor(free, dtype=torch.long, device=dev)
    afree[fidx] = torch.arange(F, device=dev)
    lv = LW[fidx].reshape(F * T, N).clamp_min(_NEG)
    umask = usable[fidx].reshape(F * T, N)
    rows = []
    for a in free:
        lw = l0[a] if l0[a] is not None else init[a].log_weights.detach()
        rows.append(_pad(lw.to(gdt), N, -math.inf))
    start = torch.stack(rows).reshape(F * T, N) if F else lv.clone()
    start = torch.where(umask, start, -math.inf)
    lse = torch.logsumexp(start, -1, keepdim=True)
    start = torch.where(torch.isfinite(lse), start - lse, lv)
    if any(x is not None for x in l0):  # keep the reference's support: (1 - eps) w + eps v
        start = torch.logaddexp(start + math.log1p(-_MIX), lv + math.log(_MIX))
    start = start.clamp_min(_NEG)
    start_is_ref = bool(torch.equal(start, lv))
    Wall = LW.exp()  # (A, T, N)
    Wstart = Wall.clone()
    if F:
        Wstart[fidx] = start.exp().reshape(F, T, N)
    # per agent and step: bounding boxes, centred particles and moments
    # (coordinate-major (A, T, d, N): reductions and elementwise work run along N)
    XT = X.transpose(-1, -2).contiguous()
    big = torch.finfo(gdt).max
    um = usable.unsqueeze(-2)
    lo = torch.where(um, XT, big).amin(-1)  # (A, T, d)
    hi = torch.where(um, XT, -big).amax(-1)
    mom = [_moments(XT, Wall)] + ([] if start_is_ref else [_moments(XT, Wstart)])
    mu0 = mom[0][0]
    xc = XT - mu0.unsqueeze(-1)  # (A, T, d, N)
    extra = 0.0 if problem.collision_width is None else float(problem.collision_width) ** 2
    pairs = list(problem.pairs)
    fset = set(free)
    el = torch.zeros(0, dtype=torch.long, device=dev)

    def candidates(rows):
        """(pair, step) blocks that may hold an entry above the bound (box test), the hot
        ones by the Gaussian estimate of their overlap first, each group in step order."""
        pidx = torch.tensor([r[0] for r in rows], dtype=torch.long, device=dev)
        ia = torch.tensor([r[1] for r in rows], dtype=torch.long, device=dev)
        ja = torch.tensor([r[2] for r in rows], dtype=torch.long, device=dev)
        logb = torch.stack([problem._log_bounds[pairs[p]] for p in pidx.tolist()]).to(gdt)
        var = h2[ia] + h2[ja] + extra  # (P, T)
        logc = -logb - 0.5 * d * torch.log(2.0 * math.pi * var)
        thr = 2.0 * var * logc  # an entry exceeds 1 below this squared distance
        gap = torch.clamp(torch.maximum(lo[ja] - hi[ia], lo[ia] - hi[ja]), min=0.0)
        span = torch.maximum(hi[ja] - lo[ia], hi[ia] - lo[ja])
        dmin, dmax = (gap * gap).sum(-1), (span * span).sum(-1)
        cand = dmin < thr
        bad = dmax < thr  # every entry above 1
        if bool(bad.any()):
            p, t = (int(v) for v in torch.nonzero(bad)[0])
            _raise_pair(int(ia[p]), int(ja[p]), t, float(logb[p, t].exp()))
        # where the boxes cannot rule out that every entry is above 1, a lower bound on
        # the largest distance (to one particle of the other cloud) nearly always can;
        # what is left is checked exactly
        y0 = XT[ja].gather(3, first_ok[ja][..., None, None].expand(-1, -1, d, 1))
        dx = XT[ia] - y0  # (P, T, d, N)
        far = torch.where(usable[ia], sum(dx[:, :, k] ** 2 for k in range(d)), -big).amax(-1)
        unsure = (far < thr) & cand
        if bool(unsure.any()):
            pu, tu = torch.nonzero(unsure, as_tuple=True)
            xi, xj = X[ia[pu], tu], X[ja[pu], tu]
            ok = usable[ia[pu], tu].unsqueeze(-1) & usable[ja[pu], tu].unsqueeze(-2)
            sqd = ((xi.unsqueeze(-2) - xj.unsqueeze(-3)) ** 2).sum(-1)
            hit = torch.where(ok, sqd, -big).flatten(1).amax(-1) < thr[pu, tu]
            if bool(hit.any()):
                q = int(torch.nonzero(hit)[0])
                _raise_pair(
                    int(ia[pu[q]]), int(ja[pu[q]]), int(tu[q]), float(logb[pu[q], tu[q]].exp())
                )
        est = torch.stack(
            [_gauss_overlap(m_[ia], c_[ia], m_[ja], c_[ja], var, logb) for m_, c_ in mom]
        ).amax(0)  # (P, T)
        hot_est = cand & (est >= 0.8 * _HOT)
        groups = []
        for sel in (hot_est, cand & ~hot_est):
            t, p = torch.nonzero(sel.transpose(0, 1), as_tuple=True)  # step-major
            groups.append((p, t))
        p = torch.cat([groups[0][0], groups[1][0]])
        t = torch.cat([groups[0][1], groups[1][1]])
        return {
            "pair": pidx[p],
            "a": ia[p],
            "b": ja[p],
            "t": t,
            "var": var[p, t],
            "logc": logc[p, t],
            "logb": logb[p, t],
            "n_hot": groups[0][0].numel(),
        }

    passes = 0
    ref_ok = True
    table = None
    empty = _Blocks(torch.zeros(0, N, N, dtype=kdt, device=dev), el, el, el, el)
    hot, cold = empty, empty
    s_cold = torch.zeros(0, dtype=wdt, device=dev)
    c0 = d0 = cold_c0 = cold_d0 = torch.zeros(0, N, dtype=wdt, device=dev)
    cold_xa = torch.zeros(0, N, d + 2, dtype=kdt, device=dev)
    cold_ya = torch.zeros(0, d + 2, N, dtype=kdt, device=dev)
    ff_rows = [(p, i, j) for p, (i, j) in enumerate(pairs) if i in fset and j in fset]
    if ff_rows:
        blk = candidates(ff_rows)
        B0 = blk["t"].numel()
        if B0:
            a_, b_, t_ = blk["a"], blk["b"], blk["t"]
            nh = blk["n_hot"]
            xa, ya = _augmented(xc, a_, b_, t_, mu0, blk["var"], blk["logc"], kdt)
            cols = [Wall] if start_is_ref else [Wall, Wstart]
            wi = torch.stack([W[a_, t_] for W in cols], 1)  # (B0, k, N)
            wj = torch.stack([W[b_, t_] for W in cols], 1)
            table = _workspace(B0 * N * N, kdt, dev, "hot").view(B0, N, N)
            sh, ch_, dh = _scan(xa[:nh], ya[:nh], wi[:nh], wj[:nh], kdt, table[:nh])
            # the cold blocks are not stored: rebuilt from their coordinates when needed
            sc, cc_, dc_ = _scan(xa[nh:], ya[nh:], wi[nh:], wj[nh:], kdt, None)
            cold_c0, cold_d0 = cc_[:, -1].to(wdt), dc_[:, -1].to(wdt)
            passes = 1
            ref_ok = bool((sh[:, 0] <= 1.0).all()) and bool((sc[:, 0] <= 1.0).all())
            bi_all = afree[a_] * T + t_
            bj_all = afree[b_] * T + t_
            pr = blk["pair"]
            hot = _Blocks(table[:nh], bi_all[:nh], bj_all[:nh], t_[:nh], pr[:nh])
            cold = _Blocks(None, bi_all[nh:], bj_all[nh:], t_[nh:], pr[nh:])
            cold_xa, cold_ya = xa[nh:], ya[nh:]
            s_cold = sc[:, -1].to(wdt)
            c0, d0 = ch_[:, -1].to(wdt), dh[:, -1].to(wdt)
    # fixed-partner blocks: the field K w_fixed on the free agent; tables dropped
    cx = torch.zeros(0, N, dtype=wdt, device=dev)
    xt = xi = xpair = el
    fx_rows = [
        (p, i, j) if i in fset else (p, j, i)
        for p, (i, j) in enumerate(pairs)
        if not (i in fset and j in fset)
    ]  # (pair, free agent, fixed agent)
    if fx_rows:
        fb = candidates(fx_rows)
        if fb["t"].numel():
            a_, b_, t_ = fb["a"], fb["b"], fb["t"]
            xa, ya = _augmented(xc, a_, b_, t_, mu0, fb["var"], fb["logc"], kdt)
            _, c, _ = _scan(xa, ya, Wall[a_, t_].unsqueeze(1), Wall[b_, t_].unsqueeze(1), kdt, None)
            passes = max(passes, 1)
            cx = c[:, 0].to(wdt)
            # with the partner fixed, the least overlap is the smallest entry of its field
            best = torch.where(usable[a_, t_], cx, math.inf).amin(-1)
            if bool((best > 1.0).any()):
                q = int(torch.nonzero(best > 1.0)[0])
                a, b = int(a_[q]), int(b_[q])
                raise ValueError(
                    f"solve_dual: infeasible safety bound for agents ({min(a, b)}, "
                    f"{max(a, b)}) at step {int(t_[q])}: agent {b} is fixed and every "
                    f"particle of agent {a} overlaps it more than the bound "
                    f"{float(fb['logb'][q].exp()):.3g}; raise the bound or sample more "
                    "particles"
                )
            xt = t_
            xi = afree[a_] * T + xt
            xpair = fb["pair"]
            ref_ok = ref_ok and bool(((Wall[a_, t_] * cx).sum(-1) <= 1.0).all())
    # walls
    mw = torch.zeros(0, N, dtype=wdt, device=dev)
    wi_ = wt = wagent = el
    if problem.walls is not None and F:
        cells = problem.walls.cells.to(dtype=gdt, device=dev)
        m = torch.stack([_wall_mass(X[a], h2[a].sqrt(), cells) for a in free])
        msk = umask.reshape(F, T, N)
        m = torch.where(msk, m / float(problem.max_wall_mass), 0.0)
        mmin = torch.where(msk, m, math.inf).amin(-1)
        if bool((mmin > 1.0).any()):
            f, t = (int(v) for v in torch.nonzero(mmin > 1.0)[0])
            raise ValueError(
                f"solve_dual: infeasible wall bound for agent {free[f]} at step {t}: every "
                f"particle's kernel puts more than max_wall_mass = {problem.max_wall_mass} "
                "of its mass inside the walls"
            )
        wf, wt = torch.nonzero(m.amax(-1) > 1.0, as_tuple=True)
        mw = m[wf, wt]
        wi_ = wf * T + wt
        wagent = fidx[wf]
        if mw.shape[0]:
            ref_ok = ref_ok and bool(((Wall[fidx[wf], wt] * mw).sum(-1) <= 1.0).all())
        mw = mw.to(wdt)
    tb = _Tables(
        free=free, T=T, N=N, wdt=wdt, kdt=kdt, lv=lv.to(wdt), usable=umask,
        start=start.to(wdt), ref_ok=ref_ok, hot=hot, cold=cold, s_cold=s_cold, table=table,
        cold_alive=torch.ones(cold.bt.numel(), dtype=torch.bool, device=dev),
        cold_c0=cold_c0, cold_d0=cold_d0, cold_xa=cold_xa, cold_ya=cold_ya,
        cold_wi0=start.exp().to(wdt)[cold.bi], cold_wj0=start.exp().to(wdt)[cold.bj],
        c0=c0, d0=d0, cx=cx, xi=xi, xt=xt, xpair=xpair, mw=mw, wi=wi_, wt=wt, wagent=wagent,
        passes=passes,
    )  # fmt: skip
    # cold blocks that start close to their bound join the passes at once
    if tb.cold.bt.numel():
        up = tb.s_cold >= _HOT
        if bool(up.any()):
            tb.c0 = tb.d0 = None  # type: ignore[assignment]  # fields to recompute
            _promote(tb, up)
    return tb


@dataclass
class _Layout:
    """The iteration restricted to a set of steps (the live ones), in local coordinates.

    Local rows are ``f * Tl + j`` for the ``j``-th step; the constraints keep their order
    (hot blocks, fixed-partner blocks, walls) and are laid out per step as ``(Tl, E)``.
    """

    Tl: int
    steps: Tensor  # (Tl,) the steps
    rows: Tensor  # (F*Tl,) full row of every local row
    cons: Tensor  # (Cl,) its constraints (indices into the full list)
    blk: Tensor  # (nbl,) its hot blocks (indices into tb.hot), ascending
    runs: list[tuple[int, int, int]]  # (first block, end block, local offset): contiguous
    bi: Tensor  # (nbl,) local row of the first agent of each block
    bj: Tensor  # (nbl,) local row of the second agent
    bt: Tensor  # (nbl,) local step of each block
    cx: Tensor  # (nxl, N) its fixed-partner fields
    xi: Tensor  # (nxl,) local row of their free agent
    mw: Tensor  # (nwl, N) its wall masses
    wi: Tensor  # (nwl,) local row of their agent
    con_t: Tensor  # (Cl,) local step of every constraint
    E: int
    flatpos: Tensor  # (Cl,) local step * E + position within the step
    gsrc: Tensor  # (F*Tl, S) slot -> row of the local sources [c, d, cx, mw, zero]
    gcon: Tensor  # (F*Tl, S) slot -> flat (Tl*E) position, Tl*E for none
    hidx: Tensor  # (F*Tl*S*S,) flat index into (Tl, E+1, E+1) (matrix dual only)
    both: Tensor  # (Tl*E,) 1 where the constraint couples two free agents
    dead: Tensor  # (F*Tl, N) _NEG on unusable particles, 0 elsewhere
    rowstep: Tensor  # (F*Tl,) local step of every local row


def _make_layout(tb: _Tables, live: Tensor) -> _Layout:
    """The layout of the steps ``live (T,)`` (bool)."""
    T, F = tb.T, len(tb.free)
    dev = tb.lv.device
    steps = torch.nonzero(live).squeeze(-1)
    Tl = steps.numel()
    stepmap = torch.full((T,), -1, dtype=torch.long, device=dev)
    stepmap[steps] = torch.arange(Tl, device=dev)
    rows = (torch.arange(F, device=dev)[:, None] * T + steps[None, :]).reshape(-1)

    def local(r: Tensor) -> Tensor:  # full row f * T + t -> local row
        return (r // T) * Tl + stepmap[r % T]

    nh, nx = tb.hot.bt.numel(), tb.xt.numel()
    blk = torch.nonzero(live[tb.hot.bt]).squeeze(-1)
    xk = torch.nonzero(live[tb.xt]).squeeze(-1)
    wk = torch.nonzero(live[tb.wt]).squeeze(-1)
    nbl, nxl, nwl = blk.numel(), xk.numel(), wk.numel()
    cons = torch.cat([blk, nh + xk, nh + nx + wk])
    bi, bj = local(tb.hot.bi[blk]), local(tb.hot.bj[blk])
    bt = stepmap[tb.hot.bt[blk]]
    xi, wi = local(tb.xi[xk]), local(tb.wi[wk])
    con_t = torch.cat([bt, stepmap[tb.xt[xk]], stepmap[tb.wt[wk]]])
    pos, E = _rank_in_group(con_t, max(Tl, 1))
    E = max(E, 1)
    flatpos = con_t * E + pos
    lidx = torch.arange(nbl, device=dev)
    srows = torch.cat([bi, bj, xi, wi])
    srcs = torch.cat([lidx, nbl + lidx, 2 * nbl + torch.arange(nxl + nwl, device=dev)])
    scons = torch.cat([flatpos[:nbl], flatpos[:nbl], flatpos[nbl:]])
    FTl = F * Tl
    srank, S = _rank_in_group(srows, max(FTl, 1))
    S = max(S, 1)
    gsrc = torch.full((FTl, S), 2 * nbl + nxl + nwl, dtype=torch.long, device=dev)
    gcon = torch.full((FTl, S), Tl * E, dtype=torch.long, device=dev)
    if srows.numel():
        gsrc[srows, srank] = srcs
        gcon[srows, srank] = scons
    hidx = gcon.new_zeros(0)
    if E > 1:  # only the matrix dual needs it
        rowt = torch.arange(FTl, device=dev) % max(Tl, 1)
        pslot = torch.where(gcon < Tl * E, gcon % E, E)
        hidx = (
            (rowt[:, None, None] * (E + 1) + pslot[:, :, None]) * (E + 1) + pslot[:, None, :]
        ).reshape(-1)
    both = torch.zeros(Tl * E, dtype=tb.wdt, device=dev)
    both[flatpos[:nbl]] = 1.0
    runs = _runs(blk.tolist()) if nbl else []
    return _Layout(
        Tl=Tl,
        steps=steps,
        rows=rows,
        cons=cons,
        blk=blk,
        runs=runs,
        bi=bi,
        bj=bj,
        bt=bt,
        cx=tb.cx[xk],
        xi=xi,
        mw=tb.mw[wk],
        wi=wi,
        con_t=con_t,
        E=E,
        flatpos=flatpos,
        gsrc=gsrc,
        gcon=gcon,
        hidx=hidx,
        both=both,
        dead=(~tb.usable[rows]) * _NEG,
        rowstep=torch.arange(FTl, device=dev) % max(Tl, 1),
    )


def _promote(tb: _Tables, sel: Tensor) -> None:
    """Move the cold blocks ``sel`` (bool mask over the cold blocks) into the passes, after
    the hot ones in the table buffer (it has room: it was sized for every block)."""
    idx = torch.nonzero(sel & tb.cold_alive).squeeze(-1)
    h, nh, n = tb.hot, tb.hot.bt.numel(), idx.numel()
    if n == 0:
        return
    torch.bmm(tb.cold_xa[idx], tb.cold_ya[idx], out=tb.table[nh : nh + n])
    tb.table[nh : nh + n].clamp_(min=_EXP_FLOOR[tb.kdt]).exp_()
    c = tb.cold
    tb.hot = _Blocks(
        tb.table[: nh + n],
        torch.cat([h.bi, c.bi[idx]]),
        torch.cat([h.bj, c.bj[idx]]),
        torch.cat([h.bt, c.bt[idx]]),
        torch.cat([h.bpair, c.bpair[idx]]),
    )
    tb.cold_alive = tb.cold_alive.clone()
    tb.cold_alive[idx] = False


# ----------------------------------------------------------------------------- passes


def _pass(tb: _Tables, W: Tensor) -> tuple[Tensor, Tensor]:
    """One pass over all the hot tables: ``c_b = tilde K_b w_j`` and ``d_b = tilde K_b^T
    w_i`` for ``W (k, F*T, N)`` (``k`` sets of weights); each chunk of tables is read once
    for all of them and for both products. Returns ``c, d (nh, k, N)``, working dtype.
    (:func:`_pass_local` on the layout of every hot block, in global rows.)"""
    blk = tb.hot
    n = blk.bt.numel()
    everything = SimpleNamespace(
        blk=torch.arange(n, device=W.device), bi=blk.bi, bj=blk.bj, runs=[(0, n, 0)]
    )
    return _pass_local(tb, everything, W)


def _runs(idx: list[int]) -> list[tuple[int, int, int]]:
    """Maximal runs of consecutive values in ascending ``idx``: ``(first, end, offset)``."""
    runs, start = [], 0
    for q in range(1, len(idx) + 1):
        if q == len(idx) or idx[q] != idx[q - 1] + 1:
            runs.append((idx[start], idx[q - 1] + 1, start))
            start = q
    return runs


def _pass_local(
    tb: _Tables,
    lay: _Layout,
    W: Tensor,
    sel: Tensor | None = None,
    fill: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """A pass over the hot blocks of ``lay``: ``W (k, F*Tl, N)`` local weights; returns
    ``c, d (nbl, k, N)`` (see :func:`_pass`), reading each table once. With ``sel (nbl,)``
    (bool) only those blocks are computed; the others are taken from ``fill = (c, d)``."""
    nbl, k, N = lay.blk.numel(), W.shape[0], tb.N
    if nbl == 0:
        z = W.new_zeros(0, k, N)
        return z, z
    Wk = W.to(tb.kdt)
    wi = Wk.index_select(1, lay.bi).transpose(0, 1)  # (nbl, k, N)
    wj = Wk.index_select(1, lay.bj).transpose(0, 1)
    if sel is None:
        runs = lay.runs
        c = torch.empty(nbl, k, N, dtype=tb.kdt, device=W.device)
        d = torch.empty(nbl, k, N, dtype=tb.kdt, device=W.device)
    else:
        pos = torch.nonzero(sel).squeeze(-1).tolist()
        runs = [(a, e, pos[o]) for a, e, o in _runs(lay.blk[pos].tolist())] if pos else []
        c, d = fill[0].to(tb.kdt).clone(), fill[1].to(tb.kdt).clone()
    ch = _chunk(N, tb.kdt)
    K = tb.hot.K
    for a, b, off in runs:
        for s0 in range(a, b, ch):
            e = min(b, s0 + ch)
            o, oe = off + s0 - a, off + e - a
            Kc = K[s0:e]
            torch.bmm(wj[o:oe], Kc.transpose(1, 2), out=c[o:oe])
            torch.bmm(wi[o:oe], Kc, out=d[o:oe])
    return c.to(tb.wdt), d.to(tb.wdt)


def _cold_check(tb: _Tables, W: Tensor, thr: float) -> tuple[Tensor, int]:
    """Overlaps of the cold blocks at ``W (F*T, N)``, exact where they may exceed ``thr``.

    Every cold block keeps reference weights ``w0_i, w0_j`` and its fields there, ``c0 =
    tilde K w0_j`` and ``d0 = tilde K^T w0_i``. With ``rho_j = max_m w_j,m / w0_j,m``,
    ``tilde K w_j <= rho_j c0`` entrywise, so ``s <= min(rho_j w_i . c0, rho_i d0 . w_j)``
    without reading the table. Only the blocks whose bound exceeds ``thr`` are rebuilt (from
    their coordinates) and evaluated exactly, which also renews their references. Returns
    ``(s, n)``: ``s (n_cold,)`` the exact overlap or its bound (at most ``thr``), ``n`` the
    number of tables built.
    """
    blk = tb.cold
    if blk.bt.numel() == 0:
        return W.new_zeros(0), 0
    wi, wj = W.index_select(0, blk.bi), W.index_select(0, blk.bj)

    def ratio(w, w0):
        r = torch.where(w0 > 0, w / w0.clamp_min(1e-300), torch.where(w > 0, math.inf, 0.0))
        return r.amax(-1)

    ub = torch.minimum(
        ratio(wj, tb.cold_wj0) * (wi * tb.cold_c0).sum(-1),
        ratio(wi, tb.cold_wi0) * (tb.cold_d0 * wj).sum(-1),
    )
    need = (ub > thr) & tb.cold_alive
    if not bool(need.any()):
        return ub, 0
    idx = torch.nonzero(need).squeeze(-1)
    K = torch.bmm(tb.cold_xa[idx], tb.cold_ya[idx]).clamp_(min=_EXP_FLOOR[tb.kdt]).exp_()
    wik, wjk = wi[idx].to(tb.kdt).unsqueeze(1), wj[idx].to(tb.kdt).unsqueeze(1)
    c = torch.bmm(wjk, K.transpose(1, 2)).squeeze(1)
    d = torch.bmm(wik, K).squeeze(1)
    exact = (wik.squeeze(1) * c).sum(-1).to(tb.wdt)
    tb.cold_c0 = tb.cold_c0.index_copy(0, idx, c.to(tb.wdt))
    tb.cold_d0 = tb.cold_d0.index_copy(0, idx, d.to(tb.wdt))
    tb.cold_wi0 = tb.cold_wi0.index_copy(0, idx, wi[idx])
    tb.cold_wj0 = tb.cold_wj0.index_copy(0, idx, wj[idx])
    return ub.index_copy(0, idx, exact), idx.numel()


def _values(tb: _Tables, W: Tensor, c: Tensor) -> Tensor:
    """Constraint values ``s_e (C,)`` (hot blocks, fixed-partner blocks, walls) at
    ``W (F*T, N)``, with ``c (nh, N)`` the hot blocks' fields at ``W``."""
    return torch.cat([
        (W.index_select(0, tb.hot.bi) * c).sum(-1),
        (W.index_select(0, tb.xi) * tb.cx).sum(-1),
        (W.index_select(0, tb.wi) * tb.mw).sum(-1),
    ])  # fmt: skip


# ------------------------------------------------------------------------------- dual


def _dual_scalar(
    lay: _Layout,
    g: Tensor,
    base: Tensor,
    r: Tensor,
    lam: Tensor,
    tau: float,
    dual_tol: Tensor,
    max_newton: int,
) -> tuple[Tensor, Tensor, int]:
    """:func:`_dual_solve` when every step holds at most one constraint (``E == 1``).

    ``g (F*Tl, N)`` is each row's gradient field (zero where the row has no constraint).
    The dual is then one concave function of one multiplier per step, ``D'(lam) =
    sum_i E_{w_i}[g_i] - r`` decreasing; projected Newton steps ``lam <- max(0, lam + D' /
    (sum_i Var_{w_i}[g_i] / (1 + tau)))`` converge without a line search (the mean of ``g``
    under the tilted weights is a convex function of ``lam`` in the cases met here, and the
    outer iteration tolerates an inexact solve).

    Row ``f * Tl + j`` can only hold the constraint of its step ``j``, so the rows are
    viewed as ``(F, Tl, N)`` and the sums over agents are sums over the first axis (rows
    without a constraint contribute zero).
    """
    T = lay.Tl
    F = g.shape[0] // max(T, 1)
    ik = 1.0 / (1.0 + tau)
    g3 = g.view(F, T, -1)
    b3 = base.view(F, T, -1) * ik
    gk = g3 * ik
    reg = 1e-12 if base.dtype == torch.float64 else 1e-7
    steps = 0
    while True:
        z = torch.addcmul(b3, lam.view(1, T, 1), gk, value=-1.0)
        w = torch.softmax(z, -1)
        gw = g3 * w
        m = gw.sum(-1)  # (F, Tl)
        grad = m.sum(0) - r
        pg = torch.where(lam > 0, grad, grad.clamp_min(0.0))
        if steps >= max_newton or not bool((pg.abs() > dual_tol).any()):
            return torch.log_softmax(z, -1).view(F * T, -1), lam, steps
        steps += 1
        h = ((gw * gk).sum(-1) - m * m * ik).sum(0)
        lam = (lam + pg / (h + reg * (h.max() + 1e-30))).clamp_min(0.0)


def _dual_solve(
    lay: _Layout,
    G: Tensor,
    base: Tensor,
    r: Tensor,
    lam: Tensor,
    tau: float,
    dual_tol: Tensor,
    max_newton: int,
) -> tuple[Tensor, Tensor, int]:
    """Maximise the subproblem's dual over ``lam >= 0`` by projected Newton steps.

    On the steps of ``lay``: ``G (F*Tl, S, N)`` gradient fields per slot, ``base (F*Tl, N)
    = log v + tau log w``, ``r (Tl*E,)``, ``lam (Tl*E,)`` the warm start.

    .. math:: z_i = (base_i - \\sum_e \\lambda_e g_{e,i}) / (1 + \\tau), \\quad
              D(\\lambda) = -(1 + \\tau) \\sum_i \\mathrm{lse}(z_i) - \\lambda \\cdot r

    The Newton step solves ``sum_i Cov_{w_i}(g) / (1 + tau) delta = grad D`` on the free set
    (``lam > 0`` or ``grad > 0``); it is shortened, per step, until the dual value does not
    decrease by more than its rounding (relative to its terms), and a step where no try
    succeeds is left as it is. Stops when the projected gradient (the linearised
    constraints' violation and the complementarity) is at most ``dual_tol``. Returns
    ``(log w'(lam), lam, steps)``.
    """
    T, E = lay.Tl, lay.E
    k = 1.0 + tau
    ik = 1.0 / k
    dt, dev = base.dtype, base.device
    FT = G.shape[0]
    scalar = G.shape[1] == 1  # one slot per row (always so when E == 1)
    gcon = lay.gcon
    gflat = gcon.reshape(-1)
    g1 = G[:, 0] if scalar else None
    zero = lam.new_zeros(1)
    reg = 1e-10 if dt == torch.float64 else 1e-6
    tiny = 1e-13 if dt == torch.float64 else 1e-6
    nE = T * E

    def primal(lam_flat: Tensor) -> tuple[Tensor, Tensor]:
        ls = torch.cat([lam_flat, zero])[gcon]  # (FT, S)
        if scalar:
            z = (base - ls * g1) * ik
        else:
            z = (base - torch.bmm(ls.unsqueeze(1), G).squeeze(1)) * ik
        return z, torch.logsumexp(z, -1)

    def value(lz: Tensor, lam_flat: Tensor) -> Tensor:
        v = lam_flat * r
        return -k * lz.view(-1, T).sum(0) - (v if E == 1 else v.view(T, E).sum(-1))

    z, lz = primal(lam)
    cur = value(lz, lam)
    failed = torch.zeros(T, dtype=torch.bool, device=dev)  # line search found no ascent
    steps = 0
    while True:
        w = torch.exp(z - lz.unsqueeze(-1))
        if scalar:
            gw = g1 * w
            m = gw.sum(-1, keepdim=True)  # (FT, 1)
        else:
            gw = G * w.unsqueeze(1)  # (FT, S, N)
            m = gw.sum(-1)  # (FT, S)
        grad = torch.zeros(nE + 1, dtype=dt, device=dev).index_add_(0, gflat, m.view(-1))
        grad = grad[:-1] - r
        freev = (lam > 0) | (grad > 0)
        pg = grad * freev
        pg_t = pg.abs() if E == 1 else pg.abs().view(T, E).amax(-1)
        live = (pg_t > dual_tol) & ~failed  # (T,) steps whose subproblem is not solved yet
        if steps >= max_newton or not bool(live.any()):
            break
        steps += 1
        if scalar:  # diagonal Hessian: the variances, per constraint
            var = (gw * g1).sum(-1) - m[:, 0] * m[:, 0]
            h = torch.zeros(nE + 1, dtype=dt, device=dev).index_add_(0, gflat, var)[:-1] * ik
            if E == 1:
                delta = pg / (h + reg * h.amax().clamp_min(1e-30))
            else:
                delta = pg / (h + reg * h.view(T, E).amax(-1).clamp_min(1e-30).repeat_interleave(E))
        else:
            cov = torch.bmm(gw, G.transpose(1, 2))
            cov = cov - m.unsqueeze(-1) * m.unsqueeze(1)
            H = torch.zeros(T * (E + 1) * (E + 1), dtype=dt, device=dev)
            H = H.index_add_(0, lay.hidx, cov.view(-1)).view(T, E + 1, E + 1)[:, :E, :E]
            fr = freev.view(T, E).to(dt)
            Hm = H * (fr.unsqueeze(-1) * fr.unsqueeze(1)) * ik
            scale = torch.diagonal(Hm, dim1=-2, dim2=-1).amax(-1, keepdim=True).clamp_min(1e-30)
            Hm.diagonal(dim1=-2, dim2=-1).add_((1.0 - fr) + reg * scale)  # Hm is fresh
            L, info = torch.linalg.cholesky_ex(Hm)
            if bool(info.any()):
                L, _ = torch.linalg.cholesky_ex(
                    Hm + torch.diag_embed((1e3 * reg) * scale.expand(T, E))
                )
            delta = torch.cholesky_solve(pg.view(T, E, 1), L).view(-1)
        livef = live.to(dt)
        alpha = livef  # per step: 0 for the solved ones (left as they are)
        # the rounding of the value is relative to its terms (each log-normaliser to about
        # eps (1 + |lse|): its weighty entries lie within a few units of it), not to their
        # cancelling sum; a gain below it cannot be seen, and the Newton step is then taken
        lr_ = (lam * r).abs()
        lr_ = lr_ if E == 1 else lr_.view(T, E).sum(-1)
        slack = tiny * (k * (1.0 + lz.abs()).view(-1, T).sum(0) + lr_)
        for _ in range(8):  # shorten the step where the dual value would fall
            a_e = alpha if E == 1 else alpha.repeat_interleave(E)
            cand = (lam + a_e * delta).clamp_min(0.0)
            zc, lzc = primal(cand)
            vc = value(lzc, cand)
            ok = vc >= cur - slack
            if bool(ok.all()):
                break
            alpha = alpha * (0.3 + 0.7 * ok.to(dt))
        okf = ok.to(dt)
        if bool(ok.all()):
            lam, z, lz, cur = cand, zc, lzc, vc
            continue
        # a step whose every try lowered the dual value is left as it is: its gain is below
        # the rounding of the value (a tiny projected gradient), and the next Newton step
        # from the same multipliers would be the same
        failed = failed | ~ok
        lam = lam + (okf if E == 1 else okf.repeat_interleave(E)) * (cand - lam)
        okr = okf.repeat(FT // T)
        z = z + okr.unsqueeze(-1) * (zc - z)
        lz = lz + okr * (lzc - lz)
        cur = cur + okf * (vc - cur)
    return z - lz.unsqueeze(-1), lam, steps


# ------------------------------------------------------------------------ model step


def _model_step(
    tb: _Tables,
    lay: _Layout,
    w: Tensor,
    lr: Tensor,
    wt: Tensor,
    c: Tensor,
    s: Tensor,
    lam_e: Tensor,
    rho: float,
    Dw: Tensor,
    Dc: Tensor,
) -> Tensor:
    """Per-step coefficients ``u (Tl, 2)`` of the step ``u_1 D_1 + u_2 D_2``.

    On the steps of ``lay``: ``w, lr = log w - log v, wt = w' (F*Tl, N)``, ``Dw (F*Tl,
    2, N)`` the directions (``D_1 = w' - w``, ``D_2`` the previous step), ``c (nbl, N)`` the
    blocks' fields ``tilde K w_j``, ``Dc (nbl, 2, N)`` their change along the directions,
    ``s, lam_e (Cl,)``. Along the directions ``s_b(u) = s_b + u . a_b + u^T B_b u`` exactly,
    with ``a_kb = D_k,i . c_b + w_i . Dc_kb`` and ``B_klb = D_k,i . Dc_lb``; linear for the
    other constraints. The merit
    ``sum KL + sum_e lam_e (s_e - 1) + rho / 2 sum_{e active} (s_e - 1)^2`` is modelled with
    KL to second order (Hessian ``diag(1 / w)``) and the penalty with ``s`` linearised; its
    minimiser, ``(1, 0)`` where the model is not convex, is clipped to the box ``[0.25, 4]
    x [-0.5, 2]`` and moved towards ``(1, 0)`` until the weights stay above a tenth of
    ``w'``.
    """
    T, F = lay.Tl, len(tb.free)
    dt = w.dtype
    nb = lay.blk.numel()
    tiny = torch.finfo(dt).tiny
    # (batched products with a single column are slow on the CPU: products and sums here)
    winv = (w > 0) / w.clamp_min(tiny)
    gf = (Dw * lr.unsqueeze(1)).sum(-1).view(F, T, 2).sum(0)  # (T, 2)
    Hf = torch.bmm(Dw * winv.unsqueeze(1), Dw.transpose(1, 2)).view(F, T, 2, 2).sum(0)
    Dwi = Dw.index_select(0, lay.bi)  # (nb, 2, N)
    a_ff = (Dwi * c.unsqueeze(1) + Dc * w.index_select(0, lay.bi).unsqueeze(1)).sum(-1)
    Bq = torch.bmm(Dwi, Dc.transpose(1, 2))  # (nb, 2, 2)
    parts = [a_ff]
    if lay.cx.shape[0]:
        parts.append((Dw.index_select(0, lay.xi) * lay.cx.unsqueeze(1)).sum(-1))
    if lay.mw.shape[0]:
        parts.append((Dw.index_select(0, lay.wi) * lay.mw.unsqueeze(1)).sum(-1))
    a = torch.cat(parts) if len(parts) > 1 else a_ff  # (Cl, 2)
    act = ((lam_e > 0) | (s > 1.0)).to(dt)
    coef = lam_e + rho * act * (s - 1.0)
    g = gf.index_add(0, lay.con_t, a * coef.unsqueeze(-1))
    H = Hf.index_add(0, lay.con_t, (rho * act)[:, None, None] * a.unsqueeze(-1) * a.unsqueeze(1))
    if nb:  # lam_e (B + B^T) / 2, twice
        H = H.index_add(0, lay.bt, lam_e[:nb, None, None] * (Bq + Bq.transpose(1, 2)))
    h00, h01, h10, h11 = H.view(T, 4).unbind(1)
    g0, g1 = g.unbind(1)
    det = h00 * h11 - h01 * h10
    ok = (h00 > 0) & (det > 1e-12 * h00 * h11)
    dd = det + (~ok).to(dt)
    # v = u - (1, 0): the departure from the subproblem's solution
    v0 = (h01 * g1 - h11 * g0) / dd - 1.0
    v1 = (h10 * g0 - h00 * g1) / dd
    ok = ok & torch.isfinite(v0) & torch.isfinite(v1)
    v0 = torch.where(ok, v0, 0.0).clamp(0.25 - 1.0, 4.0 - 1.0)
    v = torch.stack([v0, torch.where(ok, v1, 0.0).clamp(-0.5, 2.0)], -1)
    # positivity: w' + theta * delta >= w' / 10, delta the departure from w'
    delta = torch.bmm(v[lay.rowstep].unsqueeze(1), Dw).squeeze(1)  # (F*Tl, N)
    need = (-delta).clamp_min(0.0) / (0.9 * wt + tiny)  # above 1 where too long
    theta = 1.0 / need.amax(-1).view(F, T).amax(0).clamp_min(1.0)
    v = theta.unsqueeze(-1) * v
    return torch.stack([v[:, 0] + 1.0, v[:, 1]], -1)


# ------------------------------------------------------------------------------ solve


def _init_weights(problem: CouplingProblem, warm) -> list[Tensor | None]:
    """Starting log-weights per agent: free agents from the warm start where it has the
    same number of particles (as :func:`ergodic_dso.solve` does), else ``None``."""
    out: list[Tensor | None] = [None] * problem.A
    prefs = warm.preferences if isinstance(warm, SolveResult) else warm
    if prefs is None:
        return out
    prefs = list(prefs)
    if len(prefs) != problem.A:
        raise ValueError(f"warm_start must hold {problem.A} preferences, got {len(prefs)}")
    for i in problem.free_agents:
        w, q = prefs[i], problem.init[i]
        if isinstance(w, ParticlePreference) and (w.T, w.N) == (q.T, q.N):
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
) -> SolveResult:
    """Solve a weights-only particle coupling problem by exact-dual SCP (module docstring).

    Parameters
    ----------
    problem : CouplingProblem
        Every agent a :class:`ParticlePreference` with ``optimize`` ``"weights"`` or
        ``"fixed"`` (free agents on their reference's particles), ``divergence="kl"``,
        ``aggregate=False``, ``smoothness=0``.
    warm_start : SolveResult or sequence of Preference, optional
        Starting weights for the free agents (same particles; others are ignored, as by
        ``solve``); a result's multipliers are reused, when they have this problem's layout,
        unless ``multipliers`` is given.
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
        ``torch.float64`` (default for smaller ``tol``). The result has the problem's dtype.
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
        For an unsupported problem or bad options (naming them), or a bound that the fixed
        particles cannot meet at some step (naming the agents and the step).
    """
    t0 = time.perf_counter()
    _check_problem(problem)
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
    if multipliers is not None and not isinstance(multipliers, Tensor):
        raise ValueError(f"multipliers must be a Tensor, got {type(multipliers).__name__}")
    wdt = dtype if dtype is not None else (torch.float32 if tol >= 1e-5 else torch.float64)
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
            tb = _build(problem, wdt, wdt, l0)
            out = _solve(
                problem,
                tb,
                multipliers,
                t0,
                tol=float(tol),
                max_iter=max_iter,
                progress=progress,
                gtol=float(gtol),
                tau=float(tau),
                rho=float(penalty),
                accelerate=bool(accelerate),
                max_newton=max_newton,
            )
        with torch.no_grad():
            return _finish(problem, tb, *out)
    finally:
        if flushed:
            torch.set_flush_denormal(False)


# ------------------------------------------------------------------------------- loop


def _solve(
    problem, tb, multipliers, t0, *, tol, max_iter, progress, gtol, tau, rho, accelerate, max_newton
) -> tuple:
    """The outer iteration on the tables ``tb`` (see the module docstring); returns the
    arguments of :func:`_finish` after ``problem, tb``.

    Per iteration, on the live steps (local copies of the state, written back when the
    layout shrinks): the subproblem's dual at the current weights ``w`` gives ``w'``; the
    steps that meet ``tol`` and their stationarity tolerance are frozen; one pass at ``w'``
    (and at ``w' - w``) gives the fields there; the model step combines ``w' - w`` with the
    previous step; the fields follow by linearity. The cold blocks are checked every few
    iterations and at the end.
    """
    T, N = tb.T, tb.N
    F = len(tb.free)
    wdt, dev = tb.wdt, tb.lv.device
    lv = tb.lv
    n_pass = tb.passes
    nh, nx = tb.hot.bt.numel(), tb.xt.numel()
    C = nh + nx + tb.wt.numel()
    if tb.ref_ok:  # the reference meets every constraint: it is the optimum
        z = lv.new_zeros(C)
        tb.s_cold = tb.s_cold.new_zeros(tb.s_cold.shape)
        return (
            lv,
            z,
            z,
            [],
            0,
            0,
            n_pass,
            t0,
            "converged",
            "the reference weights meet every constraint",
        )
    # an agent without any constraint at a step keeps its reference there (its optimum);
    # steps without constraints and converged steps are left out of the iteration
    has_con = torch.zeros(T, dtype=torch.bool, device=dev)
    has_con[torch.cat([tb.hot.bt, tb.cold.bt, tb.xt, tb.wt])] = True
    has_row = torch.zeros(F * T, dtype=torch.bool, device=dev)
    has_row[torch.cat([tb.hot.bi, tb.hot.bj, tb.cold.bi, tb.cold.bj, tb.xi, tb.wi])] = True
    l = torch.where(has_row.unsqueeze(-1), tb.start, lv)
    w = l.exp()
    if tb.c0 is None:  # blocks joined the passes while building: fields at the start
        c, d = _pass(tb, w.unsqueeze(0))
        c, d = c[:, 0], d[:, 0]
        n_pass += 1 if nh else 0
    else:  # they came with the tables (steps without constraints hold no block)
        c, d = tb.c0, tb.d0
    s = _values(tb, w, c)
    lam_e = torch.zeros(C, dtype=wdt, device=dev)  # one multiplier per constraint
    if multipliers is not None:
        lam_e = _lam_from_al(problem, tb, multipliers, s)
    live = has_con.clone()
    con_t = torch.cat([tb.hot.bt, tb.xt, tb.wt])  # step of every constraint in the passes
    # a step whose blocks are all cold (below _HOT of their bound at the start) and whose
    # weights start at the reference is solved: the reference is its optimum, feasible
    only_cold = has_con.clone()
    only_cold[con_t] = False
    if bool(only_cold.any()):
        at_ref = (l == lv).all(-1).view(F, T).all(0)
        live = live & ~(only_cold & at_ref)
    history: list[dict] = []
    status, message = "max_iterations", ""
    inner = 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_iter, desc="dual SCP", leave=False)
    since_check, cold_reads = 0, 0
    # a weight that underflowed may grow again (half the exponent range: no subnormals)
    floor = 0.5 * math.log(torch.finfo(wdt).tiny)
    full = {"l": l, "w": w, "c": c, "d": d, "s": s, "lam": lam_e, "prev": None}
    # per-step bookkeeping in Python lists (a few dozen steps: cheaper than tensor ops)
    stall = [0] * T  # iterations stuck, per step
    stuck = [False] * T  # steps given up as infeasible
    vprev_t = torch.full((T,), -1.0, dtype=wdt, device=dev)  # last violation, per step
    if C:
        vprev_t = vprev_t.scatter_reduce(0, con_t, s - 1.0, "amax")
    vprev = vprev_t.tolist()
    live = live.tolist()  # (T,) the steps still iterated

    def enter(live):
        """Layout of the live steps and the local copies of the state."""
        lay = _make_layout(tb, torch.tensor(live, dtype=torch.bool, device=dev))
        st = {k: None for k in full}
        st["l"], st["w"] = full["l"][lay.rows], full["w"][lay.rows]
        st["c"], st["d"] = full["c"][lay.blk], full["d"][lay.blk]
        st["s"], st["lam"] = full["s"][lay.cons], full["lam"][lay.cons]
        st["lv"] = lv[lay.rows]
        st["steps"] = lay.steps.tolist()
        if full["prev"] is not None:
            pw, pc, pd = full["prev"]
            st["prev"] = (pw[lay.rows], pc[lay.blk], pd[lay.blk])
        # the objective and the violations of the steps outside the layout
        out = torch.ones(T * F, dtype=torch.bool, device=dev)
        out[lay.rows] = False
        rest_obj = float((full["w"][out] * (full["l"][out] - lv[out])).sum())
        outc = torch.ones(full["s"].numel(), dtype=torch.bool, device=dev)
        outc[lay.cons] = False
        rest_viol = float((full["s"][outc] - 1.0).max()) if bool(outc.any()) else -1.0
        return lay, st, rest_obj, rest_viol

    def leave(lay, st):
        """Write the local state back."""
        full["l"] = full["l"].index_copy(0, lay.rows, st["l"])
        full["w"] = full["w"].index_copy(0, lay.rows, st["w"])
        full["c"] = full["c"].index_copy(0, lay.blk, st["c"])
        full["d"] = full["d"].index_copy(0, lay.blk, st["d"])
        full["s"] = full["s"].index_copy(0, lay.cons, st["s"])
        full["lam"] = full["lam"].index_copy(0, lay.cons, st["lam"])
        if st["prev"] is not None:
            pw = torch.zeros_like(full["w"]).index_copy_(0, lay.rows, st["prev"][0])
            pc = torch.zeros_like(full["c"]).index_copy_(0, lay.blk, st["prev"][1])
            pd = torch.zeros_like(full["d"]).index_copy_(0, lay.blk, st["prev"][2])
            full["prev"] = (pw, pc, pd)
        else:
            full["prev"] = None

    lay, st, rest_obj, rest_viol = enter(live)
    for it in range(max_iter):
        l_l, w_l, c_l, d_l, s_l, lam_l = (st[k] for k in ("l", "w", "c", "d", "s", "lam"))
        lv_l, steps_l = st["lv"], st["steps"]
        Tl, E = lay.Tl, lay.E
        grid = s_l.new_zeros(Tl * E)
        r = 1.0 + lay.both * grid.index_copy(0, lay.flatpos, s_l)
        lam = grid.index_copy(0, lay.flatpos, lam_l)
        G = torch.cat([c_l, d_l, lay.cx, lay.mw, c_l.new_zeros(1, N)])[lay.gsrc]  # (F*Tl,S,N)
        # per step: inexact while far from feasible, as accurate as needed close to it
        dtol = torch.tensor(
            [max(_DUAL_REL * vprev[t], 0.1 * tol) for t in steps_l], dtype=wdt, device=dev
        )
        base = lv_l + tau * l_l
        if E == 1:
            lt, lam, ns = _dual_scalar(lay, G[:, 0], base, r, lam, tau, dtol, max_newton)
        else:
            lt, lam, ns = _dual_solve(lay, G, base, r, lam, tau, dtol, max_newton)
        inner += ns
        lam_l = lam[lay.flatpos]
        st["lam"] = lam_l
        dl = lt - l_l
        res_t = (1.0 + tau) * (w_l * dl * dl).sum(-1).view(F, Tl).sum(0).sqrt()  # (Tl,)
        viol_t = torch.full((Tl,), -1.0, dtype=wdt, device=dev)
        if s_l.numel():
            viol_t = viol_t.scatter_reduce(0, lay.con_t, s_l - 1.0, "amax")
        # stationarity relative to the step's objective where that is small
        kl_t = (w_l * (l_l - lv_l)).sum(-1).view(F, Tl).sum(0)
        viol_p, res_p, kl_p = torch.stack([viol_t, res_t, kl_t]).tolist()
        done_steps = []
        for j, t in enumerate(steps_l):
            v, rs = viol_p[j], res_p[j]
            gt = min(max(gtol * math.sqrt(max(2.0 * kl_p[j], 0.0)), _GTOL_FLOOR * gtol), gtol)
            # a violated step whose weights no longer move cannot be repaired: its
            # linearised constraints have no solution (the multipliers grow without bound)
            if v > tol and rs <= gt and v >= 0.99 * vprev[t]:
                stall[t] += 1
            else:
                stall[t] = 0
            vprev[t] = v
            if stall[t] >= _STALL:
                stuck[t] = True
            if (v <= tol and rs <= gt) or stall[t] >= _STALL:
                done_steps.append(t)
        viol = max(max(viol_p, default=-1.0), rest_viol, 0.0)
        obj = math.fsum(kl_p) + rest_obj
        res = max(res_p, default=0.0)
        if not all(math.isfinite(x) for x in res_p):
            res = math.nan
        history.append(
            {
                "outer": it,
                "objective": obj,
                "max_violation": viol,
                "stationarity": res,
                "dual_steps": ns,
                "passes": n_pass,
                "live_steps": sum(live),
            }
        )
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=f"{obj:.4g}", violation=f"{viol:.2g}")
        if not (math.isfinite(obj) and math.isfinite(res)):
            status, message = "failed", "non-finite weights or multipliers"
            break
        for t in done_steps:
            live[t] = False
        done = not any(live)
        since_check += 1
        last = done or it == max_iter - 1
        if tb.cold.bt.numel() and (last or since_check >= _CHECK_EVERY):
            # the blocks left out of the passes: those close to their bound join them
            since_check = 0
            tb.s_cold, read = _cold_check(tb, full["w"].index_copy(0, lay.rows, w_l), _PROMOTE)
            cold_reads += read
            up = (tb.s_cold > _PROMOTE) & tb.cold_alive
            if bool(up.any()):
                leave(lay, st)
                for t in torch.unique(tb.cold.bt[up]).tolist():
                    live[t] = True
                n_old = tb.hot.bt.numel()
                _promote(tb, up)
                n_new = tb.hot.bt.numel() - n_old
                lm = full["lam"]
                full["lam"] = torch.cat([lm[:n_old], lm.new_zeros(n_new), lm[n_old:]])
                # the fields of the new blocks (the others are up to date)
                Kn, hb = tb.hot.K[n_old:], tb.hot
                Wk = full["w"].to(tb.kdt)
                cn = torch.bmm(Wk[hb.bj[n_old:]].unsqueeze(1), Kn.transpose(1, 2)).squeeze(1)
                dn = torch.bmm(Wk[hb.bi[n_old:]].unsqueeze(1), Kn).squeeze(1)
                full["c"] = torch.cat([full["c"], cn.to(wdt)])
                full["d"] = torch.cat([full["d"], dn.to(wdt)])
                cold_reads += n_new
                full["s"] = _values(tb, full["w"], full["c"])
                full["prev"] = None
                lay, st, rest_obj, rest_viol = enter(live)
                continue
        if done:
            status = "converged"
            if any(stuck):
                bad = [t for t in range(T) if stuck[t]]
                status = "infeasible"
                message = (
                    f"the bounds cannot be met together at steps {bad}: the violation "
                    "stays while the weights no longer move"
                )
            break
        if float(lam_l.max()) > 1e12:
            bad = torch.unique(lay.steps[lay.con_t[lam_l > 1e12]]).tolist()
            status = "infeasible"
            message = f"the multipliers diverge: the bounds cannot be met together at steps {bad}"
            break
        if it == max_iter - 1:
            break
        keep = [live[t] for t in steps_l]
        all_live = all(keep)
        live_l = None if all_live else torch.tensor(keep, dtype=torch.bool, device=dev)
        if not all_live:  # the steps done now stay as they are
            lt = torch.where(live_l[lay.rowstep].unsqueeze(-1), lt, l_l)
        wt_l = lt.exp()
        D1 = wt_l - w_l
        if all_live:
            ct, dtt = _pass_local(tb, lay, torch.stack([wt_l, D1]))
        else:  # the blocks of the frozen steps keep their fields
            zc = torch.zeros_like(c_l)
            ct, dtt = _pass_local(
                tb,
                lay,
                torch.stack([wt_l, D1]),
                live_l[lay.bt],
                (torch.stack([c_l, zc], 1), torch.stack([d_l, zc], 1)),
            )
        n_pass += 1
        c_new, Dc1, d_new, Dd1 = ct[:, 0], ct[:, 1], dtt[:, 0], dtt[:, 1]
        prev = st["prev"]
        if prev is not None:
            Dw = torch.stack([D1, prev[0]], 1)  # (F*Tl, 2, N)
            Dc = torch.stack([Dc1, prev[1]], 1)  # (nbl, 2, N)
        else:
            Dw, Dc = D1.unsqueeze(1), Dc1.unsqueeze(1)
        if accelerate and prev is not None:  # (the first step has nothing to combine)
            u = _model_step(tb, lay, w_l, l_l - lv_l, wt_l, c_l, s_l, lam_l, rho, Dw, Dc)
        else:
            u = torch.zeros(Tl, Dw.shape[1], dtype=wdt, device=dev)
            u[:, 0] = 1.0
        if not all_live:
            u = u * live_l.unsqueeze(-1)  # frozen steps stay
        urow = u[lay.rowstep]  # (F*Tl, m)
        ublk = u[lay.bt]  # (nbl, m)
        # w + sum_k u_k D_k; its fields anchored on the fresh ones at w' = w + D_1
        step_w = torch.bmm(urow.unsqueeze(1), Dw).squeeze(1)
        c_next = c_new + (ublk[:, :1] - 1.0) * Dc1
        d_next = d_new + (ublk[:, :1] - 1.0) * Dd1
        if prev is not None:
            c_next = c_next + ublk[:, 1:] * prev[1]
            d_next = d_next + ublk[:, 1:] * prev[2]
        w_new = (w_l + step_w).clamp_min(0.0)
        st["prev"] = (step_w, c_next - c_l, d_next - d_l)
        st["w"], st["l"] = w_new, torch.log(w_new).clamp_min(floor) + lay.dead
        st["c"], st["d"] = c_next, d_next
        st["s"] = _values_local(lay, w_new, c_next)
        n_live = sum(live)
        frozen = (Tl - n_live) * lay.gsrc.numel() // max(Tl, 1) * N  # entries (F S N)
        if n_live <= _SHRINK * Tl and frozen >= _SHRINK_MIN:  # a smaller layout pays off
            leave(lay, st)
            lay, st, rest_obj, rest_viol = enter(live)
    if bar is not None:
        bar.close()
    leave(lay, st)
    if tb.cold.bt.numel():  # the report needs them at the final weights, exact above 1
        tb.s_cold, read = _cold_check(tb, full["w"], 1.0)
        cold_reads += read
    # tables of cold blocks read one by one count as (a fraction of) passes
    stored = tb.hot.bt.numel() + int(tb.cold_alive.sum())
    n_pass += math.ceil(cold_reads / stored) if cold_reads else 0
    return (
        full["l"],
        full["s"],
        full["lam"],
        history,
        len(history),
        inner,
        n_pass,
        t0,
        status,
        message,
    )


def _values_local(lay: _Layout, w: Tensor, c: Tensor) -> Tensor:
    """Values of the constraints of ``lay`` at its weights ``w (F*Tl, N)``, with ``c (nbl,
    N)`` the fields of its blocks."""
    return torch.cat([
        (w.index_select(0, lay.bi) * c).sum(-1),
        (w.index_select(0, lay.xi) * lay.cx).sum(-1),
        (w.index_select(0, lay.wi) * lay.mw).sum(-1),
    ])  # fmt: skip


def _evaluate_only(problem: CouplingProblem, tol: float, t0: float) -> SolveResult:
    """No free agent: the constraints are constants, evaluated by the problem itself."""
    prefs = [q.detach() for q in problem.init]
    with torch.no_grad():
        viol = problem.violation_report(prefs)
    maxv = max((float(v.max()) for v in viol.values() if v.numel()), default=0.0)
    n = len(problem.pairs) * problem.T + (problem.A * problem.T if problem.walls else 0)
    status = "converged" if maxv <= tol else "infeasible"
    return SolveResult(
        preferences=prefs,
        objective=0.0,
        max_violation=maxv,
        converged=status == "converged",
        status=status,
        violations=viol,
        multipliers=torch.zeros(n, dtype=problem.dtype, device=problem.device),
        penalty=0.0,
        seconds=time.perf_counter() - t0,
        message="no free agent; constraints evaluated only",
    )


def _lam_from_al(problem: CouplingProblem, tb: _Tables, multipliers: Tensor, s: Tensor) -> Tensor:
    """Multipliers in the augmented Lagrangian's layout and convention, one per constraint.

    The AL multiplier ``mu`` of ``log s <= 0`` enters stationarity as ``mu grad s / s``, so
    ``lam = mu / s`` (``s`` at the start, at least 0.1); walls share the convention."""
    T = tb.T
    P = len(problem.pairs)
    n_w = problem.A * T if problem.walls is not None else 0
    mu = multipliers.detach().to(dtype=tb.wdt, device=tb.lv.device).reshape(-1)
    if mu.numel() != P * T + n_w:
        raise ValueError(
            f"multipliers must hold {P * T + n_w} values (pairs x steps"
            f"{', then agents x steps' if n_w else ''}), got {mu.numel()}"
        )
    if not bool(torch.isfinite(mu).all()):
        raise ValueError("multipliers must be finite")
    mu = mu.clamp_min(0.0)
    pair_mu = mu[: P * T].reshape(P, T)
    parts = [pair_mu[tb.hot.bpair, tb.hot.bt], pair_mu[tb.xpair, tb.xt]]
    parts.append(mu[P * T :].reshape(problem.A, T)[tb.wagent, tb.wt] if n_w else mu[:0])
    lam_e = torch.cat(parts)
    nb = tb.hot.bt.numel() + tb.xt.numel()
    return lam_e / torch.cat([s[:nb].clamp_min(0.1), s.new_ones(s.numel() - nb)])


def _finish(problem, tb, l, s, lam_e, history, outer, inner, n_pass, t0, status, message):
    """The :class:`SolveResult`: preferences, the KL objective as the problem computes it,
    violations and multipliers in the problem's layout (cold blocks from their last check,
    pruned blocks exactly 0)."""
    T, F, A = tb.T, len(tb.free), problem.A
    pdt, dev = problem.dtype, tb.lv.device
    l3 = torch.where(tb.usable & (l > 0.5 * _NEG), l, -math.inf).reshape(F, T, -1)
    prefs: list[Preference] = []
    for a, q in enumerate(problem.init):
        if a in tb.free:
            lw = l3[tb.free.index(a), :, : q.N].to(torch.float64)
            lw = (lw - torch.logsumexp(lw, -1, keepdim=True)).to(q.dtype)
            prefs.append(
                ParticlePreference(q.particles.detach(), lw, q.bandwidth.detach(), validate=False)
            )
        else:
            prefs.append(q.detach())
    obj = float(problem.divergence_terms(prefs).sum()) if F else 0.0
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
    maxv = max((float(v.max()) for v in violations.values() if v.numel()), default=0.0)
    mult = torch.cat(parts) if parts else torch.zeros(0, dtype=pdt, device=dev)
    return SolveResult(
        preferences=prefs,
        objective=obj,
        max_violation=maxv,
        converged=status == "converged",
        status=status,
        violations=violations,
        multipliers=mult,
        penalty=0.0,
        history=history,
        iterations=outer,
        inner_iterations=inner,
        evaluations=n_pass,
        seconds=time.perf_counter() - t0,
        message=message,
    )
