"""The kernel tables of a dual solve (:mod:`ergodic_dso.solvers.dual`): the exact pruning
of blocks that cannot be violated, the hot and cold blocks, the fixed-partner fields and
the wall masses, and the move of cold blocks into the passes."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import Tensor

from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.solvers.dual import _fused
from ergodic_dso.solvers.dual._kernels import EXP_FLOOR, workspace
from ergodic_dso.solvers.dual._kernels import augmented as _augmented
from ergodic_dso.solvers.dual._kernels import scan as _scan

NEG = -1e30  # log of a zero weight (finite, so that differences of logs stay finite)
HOT = 0.9  # blocks starting below this fraction of their bound are only checked
_MIX = 1e-9  # share of the reference mixed into a warm start (keeps its support)


@dataclass
class _Blocks:
    """Free-free (pair, step) blocks: tables and where they sit (rows ``f * T + t``)."""

    K: Tensor | None  # (n, N, N) tilde K, rows are the first agent's particles
    bi: Tensor  # (n,) row of the first agent
    bj: Tensor  # (n,) row of the second agent
    bt: Tensor  # (n,) step
    bpair: Tensor  # (n,) index into problem.pairs


@dataclass
class Tables:
    """What one solve needs. ``F`` free agents; weights are ``(F*T, N)``, row ``f*T + t``."""

    free: list[int]
    T: int
    N: int
    wdt: torch.dtype  # working dtype (weights, multipliers, dual)
    kdt: torch.dtype  # kernel tables
    lv: Tensor  # (F*T, N) reference log-weights, NEG on unusable particles
    usable: Tensor  # (F*T, N) bool
    start: Tensor  # (F*T, N) starting log-weights
    ref_ok: bool  # the reference weights meet every constraint
    hot: _Blocks  # blocks in the passes, in step order
    cold: _Blocks  # blocks only checked
    s_cold: Tensor  # (n_cold,) their overlaps (or upper bounds, see cold_check)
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
    fused: bool = False  # the fused CPU kernels (:mod:`._fused`) instead of torch's
    arrays: dict = field(default_factory=dict)  # numpy views for the fused kernels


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


@dataclass
class _Geometry:
    """What the blocks of one solve are built from, per agent and step (float64)."""

    # the particles, (A, T, N, d); unusable ones moved onto a usable one
    X: Tensor
    XT: Tensor  # (A, T, d, N), coordinate-major
    h2: Tensor  # (A, T) squared bandwidths
    usable: Tensor  # (A, T, N) bool
    first_ok: Tensor  # (A, T) a usable particle
    # bounding boxes and moments
    lo: Tensor  # (A, T, d)
    hi: Tensor  # (A, T, d)
    mom: list[tuple[Tensor, Tensor]]  # means and covariances under each weight set of Wk
    mu0: Tensor  # (A, T, d) the means at Wall
    xc: Tensor  # (A, T, d, N) the particles centred on them
    # the weights, (A, T, N)
    Wall: Tensor  # the references of free agents, the weights of fixed ones
    Wk: Tensor  # (k, A, T, N) Wall, and the starting weights where the start differs
    # the free agents' rows (F*T, N)
    afree: Tensor  # (A,) position of each agent among the free ones (-1: fixed)
    lv: Tensor  # reference log-weights, NEG on unusable particles
    umask: Tensor  # bool, the usable particles
    start: Tensor  # starting log-weights
    extra: float  # rho^2, the extra variance of the collision kernel
    fused: bool  # the blocks built, bounded and selected by the fused kernels


class _Candidates(NamedTuple):
    """(pair, step) blocks that may be violated: the hot ones first (``n_hot``), each
    group in step order; per block ``(n,)``."""

    pair: Tensor  # index into problem.pairs
    a: Tensor  # first agent (the free one for a fixed partner)
    b: Tensor  # second agent
    t: Tensor  # step
    var: Tensor  # kernel variance h_a^2 + h_b^2 + rho^2
    logc: Tensor  # log of the kernel's normaliser over the bound
    logb: Tensor  # log of the bound
    n_hot: int


class _PairBlocks(NamedTuple):
    """The free-free blocks: tables of the hot ones, coordinates and fields of the cold
    ones (see :class:`Tables`)."""

    hot: _Blocks
    cold: _Blocks
    table: Tensor | None
    s_cold: Tensor
    c0: Tensor
    d0: Tensor
    cold_c0: Tensor
    cold_d0: Tensor
    cold_xa: Tensor
    cold_ya: Tensor
    ref_ok: bool  # the reference weights meet these constraints
    passes: int


class _FixedBlocks(NamedTuple):
    """The fixed-partner blocks, reduced to the fields ``tilde K w_fixed`` (``(X, N)``)."""

    cx: Tensor
    xi: Tensor
    xt: Tensor
    xpair: Tensor
    ref_ok: bool
    passes: int


class _WallRows(NamedTuple):
    """The walls that can be violated: per-particle masses over ``p_wall`` (``(W, N)``)."""

    mw: Tensor
    wi: Tensor
    wt: Tensor
    wagent: Tensor
    ref_ok: bool


def build_tables(
    problem: CouplingProblem,
    kdt: torch.dtype,
    wdt: torch.dtype,
    l0: list[Tensor | None],
    fused: bool = False,
) -> Tables:
    """Check the bounds and build the tables, the fields and the index maps.

    ``l0`` holds starting log-weights per agent (``None``: the problem's init). Geometry
    is computed in float64 whatever the working dtype. ``fused``: build with the fused CPU
    kernels (:mod:`ergodic_dso.solvers.dual._fused`), and mark the tables for them.
    """
    geo = _geometry(problem, l0, fused)
    free, T, N = problem.free_agents, problem.T, geo.X.shape[2]
    dev = problem.device
    pb = _pair_blocks(problem, geo, kdt, wdt)
    fx = _fixed_blocks(problem, geo, kdt, wdt)
    wr = _wall_rows(problem, geo, wdt)
    cold, start = pb.cold, geo.start
    w0 = start.exp().to(wdt)  # the start weights: the cold blocks' first references
    tb = Tables(
        free=free, T=T, N=N, wdt=wdt, kdt=kdt, lv=geo.lv.to(wdt), usable=geo.umask,
        start=start.to(wdt), ref_ok=pb.ref_ok and fx.ref_ok and wr.ref_ok, hot=pb.hot,
        cold=cold, s_cold=pb.s_cold, table=pb.table,
        cold_alive=torch.ones(cold.bt.numel(), dtype=torch.bool, device=dev),
        cold_c0=pb.cold_c0.contiguous(), cold_d0=pb.cold_d0.contiguous(),
        cold_xa=pb.cold_xa, cold_ya=pb.cold_ya,
        cold_wi0=w0.index_select(0, cold.bi), cold_wj0=w0.index_select(0, cold.bj),
        c0=pb.c0, d0=pb.d0, cx=fx.cx, xi=fx.xi, xt=fx.xt, xpair=fx.xpair, mw=wr.mw, wi=wr.wi,
        wt=wr.wt, wagent=wr.wagent, passes=max(pb.passes, fx.passes), fused=fused,
    )  # fmt: skip
    # cold blocks that start close to their bound join the passes at once
    if tb.cold.bt.numel():
        up = tb.s_cold >= HOT
        if bool(up.any()):
            tb.c0 = tb.d0 = None  # type: ignore[assignment]  # fields to recompute
            promote(tb, up)
    return tb


def _geometry(
    problem: CouplingProblem, l0: list[Tensor | None], fused: bool = False
) -> _Geometry:
    """Particles, weights, bounding boxes and moments of every agent and step (``fused``:
    the boxes and moments by the fused kernels, else the tensor operations; the blocks
    built from this geometry follow its choice)."""
    A, T, d = problem.A, problem.T, problem.d
    dev = problem.device
    gdt = torch.float64
    init = problem.init
    free = problem.free_agents
    F = len(free)
    N = max(q.N for q in init)
    # (stacked in the problem's dtype, then converted once: elementwise operations, so the
    # same values as agent by agent)
    X = torch.stack([_pad(q.particles.detach(), N, 0.0) for q in init]).to(gdt)  # (A,T,N,d)
    h2 = (torch.stack([q.bandwidth.detach() for q in init]) ** 2).to(gdt)  # (A, T)
    LW = torch.stack(
        [
            _pad(
                (problem.references[a] if problem.modes[a] != "fixed" else q).log_weights.detach(),
                N,
                -math.inf,
            )
            for a, q in enumerate(init)
        ]
    ).to(gdt)  # (A, T, N): the references of free agents, the weights of fixed ones
    usable = LW > -math.inf
    first_ok = usable.to(torch.int64).argmax(-1)  # (A, T) a usable particle
    if not bool(usable.all()):
        x0 = torch.gather(X, 2, first_ok[..., None, None].expand(A, T, 1, d))
        X = torch.where(usable.unsqueeze(-1), X, x0)  # unusable particles sit on a usable one
    afree = torch.full((A,), -1, dtype=torch.long, device=dev)
    fidx = torch.tensor(free, dtype=torch.long, device=dev)
    afree[fidx] = torch.arange(F, device=dev)
    lv = LW[fidx].reshape(F * T, N).clamp_min(NEG)
    umask = usable[fidx].reshape(F * T, N)
    rows = []
    for a in free:
        lw = l0[a] if l0[a] is not None else init[a].log_weights.detach()
        rows.append(_pad(lw, N, -math.inf))
    start = torch.stack(rows).to(gdt).reshape(F * T, N) if F else lv.clone()
    start = torch.where(umask, start, -math.inf)
    lse = torch.logsumexp(start, -1, keepdim=True)
    start = torch.where(torch.isfinite(lse), start - lse, lv)
    if any(x is not None for x in l0):  # keep the reference's support: (1 - eps) w + eps v
        start = torch.logaddexp(start + math.log1p(-_MIX), lv + math.log(_MIX))
    start = start.clamp_min(NEG)
    start_is_ref = bool(torch.equal(start, lv))
    Wall = LW.exp()  # (A, T, N)
    Wstart = Wall.clone()
    if F:
        Wstart[fidx] = start.exp().reshape(F, T, N)
    # per agent and step: bounding boxes, centred particles and moments
    # (coordinate-major (A, T, d, N): reductions and elementwise work run along N)
    XT = X.transpose(-1, -2).contiguous()
    big = torch.finfo(gdt).max
    if fused:
        lo, hi = _fused.boxes(XT, usable, big)  # (A, T, d)
    else:
        um = usable.unsqueeze(-2)
        lo = torch.where(um, XT, big).amin(-1)  # (A, T, d)
        hi = torch.where(um, XT, -big).amax(-1)
    Wk = torch.stack([Wall] if start_is_ref else [Wall, Wstart])  # (k, A, T, N)
    mom = _fused.moments(XT, Wk) if fused else [_moments(XT, W) for W in Wk]
    mu0 = mom[0][0]
    xc = XT - mu0.unsqueeze(-1)  # (A, T, d, N)
    extra = 0.0 if problem.collision_width is None else float(problem.collision_width) ** 2
    return _Geometry(
        X=X, XT=XT, h2=h2, usable=usable, first_ok=first_ok, lo=lo, hi=hi, mom=mom, mu0=mu0,
        xc=xc, Wall=Wall, Wk=Wk, afree=afree, lv=lv, umask=umask, start=start, extra=extra,
        fused=fused,
    )  # fmt: skip


def _candidates(
    problem: CouplingProblem, geo: _Geometry, rows: list[tuple[int, int, int]]
) -> _Candidates:
    """(pair, step) blocks of the pairs ``rows`` ``(pair, a, b)`` that may hold an entry
    above the bound (box test), the hot ones by the Gaussian estimate of their overlap
    first, each group in step order."""
    d, dev, gdt = problem.d, problem.device, torch.float64
    pairs = list(problem.pairs)
    X, XT, h2, usable, first_ok = geo.X, geo.XT, geo.h2, geo.usable, geo.first_ok
    lo, hi, mom, extra = geo.lo, geo.hi, geo.mom, geo.extra
    big = torch.finfo(gdt).max
    pidx = torch.tensor([r[0] for r in rows], dtype=torch.long, device=dev)
    ia = torch.tensor([r[1] for r in rows], dtype=torch.long, device=dev)
    ja = torch.tensor([r[2] for r in rows], dtype=torch.long, device=dev)
    logb = torch.stack([problem.log_bounds[pairs[p]] for p in pidx.tolist()]).to(gdt)
    var = h2[ia] + h2[ja] + extra  # (P, T)
    logc = -logb - 0.5 * d * torch.log(2.0 * math.pi * var)
    thr = 2.0 * var * logc  # an entry exceeds 1 below this squared distance
    if geo.fused and d <= 3:  # the tests and the order below in one kernel
        bad, hit, fields, n_hot = _fused.candidate_blocks(
            XT, usable, first_ok, lo, hi, mom, pidx, ia, ja, var, logc, logb, thr, big, 0.8 * HOT
        )
        for q in (bad, hit):
            if q >= 0:
                p, t = divmod(q, thr.shape[1])
                _raise_pair(int(ia[p]), int(ja[p]), t, float(logb[p, t].exp()))
        return _Candidates(*fields, n_hot=n_hot)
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
    # what is left is checked exactly (both on the candidate blocks only)
    pc, tc = torch.nonzero(cand, as_tuple=True)
    unsure = torch.zeros_like(cand)
    if pc.numel():
        ic, jc = ia[pc], ja[pc]
        if geo.fused:
            far = _fused.far_from_first(XT, usable, first_ok, ic, jc, tc, big)
        else:
            y0 = XT[jc, tc, :, first_ok[jc, tc]]  # (M, d)
            dx = XT[ic, tc] - y0.unsqueeze(-1)  # (M, d, N)
            far = torch.where(usable[ic, tc], sum(dx[:, k] ** 2 for k in range(d)), -big)
            far = far.amax(-1)
        unsure[pc, tc] = far < thr[pc, tc]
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
    if geo.fused:
        est = _fused.gauss_estimates(mom, ia, ja, var, logb)
    else:
        est = torch.stack(
            [_gauss_overlap(m_[ia], c_[ia], m_[ja], c_[ja], var, logb) for m_, c_ in mom]
        ).amax(0)  # (P, T)
    hot_est = cand & (est >= 0.8 * HOT)
    groups = []
    for sel in (hot_est, cand & ~hot_est):
        t, p = torch.nonzero(sel.transpose(0, 1), as_tuple=True)  # step-major
        groups.append((p, t))
    p = torch.cat([groups[0][0], groups[1][0]])
    t = torch.cat([groups[0][1], groups[1][1]])
    return _Candidates(
        pair=pidx[p],
        a=ia[p],
        b=ja[p],
        t=t,
        var=var[p, t],
        logc=logc[p, t],
        logb=logb[p, t],
        n_hot=groups[0][0].numel(),
    )


def _scan_cold(
    geo: _Geometry, blk: _Candidates, xa: Tensor, ya: Tensor, wi: Tensor, wj: Tensor,
    kdt: torch.dtype,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """The cold group's (blocks ``n_hot:`` of ``blk``) overlaps at the reference and at
    the start ``(B,)`` and fields at the start ``c0, d0 (B, N)``: swept from their
    coordinates ``xa, ya`` (the weights ``wi, wj (B0, k, N)``: the reference, then the
    start where it differs) and dropped. With the fused kernels (``geo.fused``) and planar
    particles, bounds from a grid over each cloud first (:func:`._fused.tile_bounds`):
    a block whose bound stays below ``HOT`` at the start and 1 at the reference keeps the
    bounds in place of its overlaps and fields and is not swept. The loop only compares
    them with thresholds, and a block is rebuilt whenever its bound exceeds one, so its
    decisions are those of the exact values."""
    nh = blk.n_hot
    XT = geo.XT
    scan = _fused.scan if geo.fused else _scan
    cells = _fused.tile_cells(XT.shape[3], xa.shape[0] - nh) if geo.fused else 0
    if cells and XT.shape[2] == 2:
        sl = slice(nh, None)
        ub, c0, d0 = _fused.tile_bounds(
            XT, geo.lo, geo.hi, geo.Wk, blk.a[sl], blk.b[sl], blk.t[sl], blk.var[sl], blk.logc[sl],
            kdt, cells,
        )  # fmt: skip
        s_ref, s = ub[:, 0], ub[:, -1]
        sweep = torch.nonzero((s >= HOT) | (s_ref > 1.0)).squeeze(-1)
        if sweep.numel():
            q = sweep + nh
            ss, cs, ds = scan(xa[q], ya[q], wi[q], wj[q], kdt, None)
            s_ref = s_ref.index_copy(0, sweep, ss[:, 0].double())
            s = s.index_copy(0, sweep, ss[:, -1].double())
            c0 = c0.index_copy(0, sweep, cs[:, -1].double())
            d0 = d0.index_copy(0, sweep, ds[:, -1].double())
        return s_ref, s, c0, d0
    s, c, d = scan(xa[nh:], ya[nh:], wi[nh:], wj[nh:], kdt, None)
    return s[:, 0], s[:, -1], c[:, -1], d[:, -1]


def _pair_blocks(
    problem: CouplingProblem, geo: _Geometry, kdt: torch.dtype, wdt: torch.dtype
) -> _PairBlocks:
    """The free-free blocks: the hot ones built into the workspace, the cold ones scanned
    (their overlaps and fields at the start, or bounds on them: :func:`_scan_cold`) and
    dropped (``geo.fused``: the fused kernels' coordinates and sweep, and the cold blocks'
    bounds from grids first; else the tensor operations)."""
    scan, augmented = (_fused.scan, _fused.augmented) if geo.fused else (_scan, _augmented)
    T, d, N = problem.T, problem.d, geo.X.shape[2]
    dev = problem.device
    fset = set(problem.free_agents)
    pairs = list(problem.pairs)
    el = torch.zeros(0, dtype=torch.long, device=dev)
    xc, mu0, afree = geo.xc, geo.mu0, geo.afree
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
        blk = _candidates(problem, geo, ff_rows)
        B0 = blk.t.numel()
        if B0:
            a_, b_, t_ = blk.a, blk.b, blk.t
            nh = blk.n_hot
            xa, ya = augmented(xc, a_, b_, t_, mu0, blk.var, blk.logc, kdt)
            # the weights of each block's two agents, (B0, k, N): the reference (and the
            # start), gathered in the tables' dtype
            Wc = geo.Wk.to(kdt).flatten(1, 2)  # (k, A T, N)
            wi = Wc.index_select(1, a_ * T + t_).transpose(0, 1)
            wj = Wc.index_select(1, b_ * T + t_).transpose(0, 1)
            table = workspace(B0 * N * N, kdt, dev, "hot").view(B0, N, N)
            sh, ch_, dh = scan(xa[:nh], ya[:nh], wi[:nh], wj[:nh], kdt, table[:nh])
            # the cold blocks are not stored: rebuilt from their coordinates when needed
            sc_ref, sc, cold_c0, cold_d0 = _scan_cold(geo, blk, xa, ya, wi, wj, kdt)
            cold_c0, cold_d0 = cold_c0.to(wdt), cold_d0.to(wdt)
            passes = 1
            ref_ok = bool((sh[:, 0] <= 1.0).all()) and bool((sc_ref <= 1.0).all())
            bi_all = afree[a_] * T + t_
            bj_all = afree[b_] * T + t_
            pr = blk.pair
            hot = _Blocks(table[:nh], bi_all[:nh], bj_all[:nh], t_[:nh], pr[:nh])
            cold = _Blocks(None, bi_all[nh:], bj_all[nh:], t_[nh:], pr[nh:])
            cold_xa, cold_ya = xa[nh:], ya[nh:]
            s_cold = sc.to(wdt)
            c0, d0 = ch_[:, -1].to(wdt), dh[:, -1].to(wdt)
    return _PairBlocks(
        hot=hot, cold=cold, table=table, s_cold=s_cold, c0=c0, d0=d0, cold_c0=cold_c0,
        cold_d0=cold_d0, cold_xa=cold_xa, cold_ya=cold_ya, ref_ok=ref_ok, passes=passes,
    )  # fmt: skip


def _fixed_blocks(
    problem: CouplingProblem, geo: _Geometry, kdt: torch.dtype, wdt: torch.dtype
) -> _FixedBlocks:
    """The blocks of a free agent with a fixed partner, reduced to their fields
    (``geo.fused``: by the fused kernels)."""
    scan, augmented = (_fused.scan, _fused.augmented) if geo.fused else (_scan, _augmented)
    T, N = problem.T, geo.X.shape[2]
    dev = problem.device
    fset = set(problem.free_agents)
    pairs = list(problem.pairs)
    el = torch.zeros(0, dtype=torch.long, device=dev)
    Wall, usable, xc, mu0, afree = geo.Wall, geo.usable, geo.xc, geo.mu0, geo.afree
    passes, ref_ok = 0, True
    # fixed-partner blocks: the field K w_fixed on the free agent; tables dropped
    cx = torch.zeros(0, N, dtype=wdt, device=dev)
    xt = xi = xpair = el
    fx_rows = [
        (p, i, j) if i in fset else (p, j, i)
        for p, (i, j) in enumerate(pairs)
        if not (i in fset and j in fset)
    ]  # (pair, free agent, fixed agent)
    if fx_rows:
        fb = _candidates(problem, geo, fx_rows)
        if fb.t.numel():
            a_, b_, t_ = fb.a, fb.b, fb.t
            xa, ya = augmented(xc, a_, b_, t_, mu0, fb.var, fb.logc, kdt)
            _, c, _ = scan(xa, ya, Wall[a_, t_].unsqueeze(1), Wall[b_, t_].unsqueeze(1), kdt, None)
            passes = 1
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
                    f"{float(fb.logb[q].exp()):.3g}; raise the bound or sample more "
                    "particles"
                )
            xt = t_
            xi = afree[a_] * T + xt
            xpair = fb.pair
            ref_ok = bool(((Wall[a_, t_] * cx).sum(-1) <= 1.0).all())
    return _FixedBlocks(cx=cx, xi=xi, xt=xt, xpair=xpair, ref_ok=ref_ok, passes=passes)


def _wall_rows(problem: CouplingProblem, geo: _Geometry, wdt: torch.dtype) -> _WallRows:
    """The (agent, step) wall constraints that can be violated."""
    free, T, N = problem.free_agents, problem.T, geo.X.shape[2]
    F = len(free)
    dev, gdt = problem.device, torch.float64
    X, h2, umask, Wall = geo.X, geo.h2, geo.umask, geo.Wall
    fidx = torch.tensor(free, dtype=torch.long, device=dev)
    el = torch.zeros(0, dtype=torch.long, device=dev)
    ref_ok = True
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
            ref_ok = bool(((Wall[fidx[wf], wt] * mw).sum(-1) <= 1.0).all())
        mw = mw.to(wdt)
    return _WallRows(mw=mw, wi=wi_, wt=wt, wagent=wagent, ref_ok=ref_ok)


def promote(tb: Tables, sel: Tensor) -> None:
    """Move the cold blocks ``sel`` (bool mask over the cold blocks) into the passes, after
    the hot ones in the table buffer (it has room: it was sized for every block)."""
    idx = torch.nonzero(sel & tb.cold_alive).squeeze(-1)
    h, nh, n = tb.hot, tb.hot.bt.numel(), idx.numel()
    if n == 0:
        return
    if tb.fused:
        _fused.build(tb.cold_xa[idx], tb.cold_ya[idx], tb.kdt, tb.table[nh : nh + n])
    else:
        torch.bmm(tb.cold_xa[idx], tb.cold_ya[idx], out=tb.table[nh : nh + n])
        tb.table[nh : nh + n].clamp_(min=EXP_FLOOR[tb.kdt]).exp_()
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
