"""Passes over the hot tables (both products per chunk of tables, read once) and the
layout of the live steps in local coordinates (:mod:`ergodic_dso.solvers.dual`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import torch
from torch import Tensor

from ergodic_dso.solvers.dual import _fused
from ergodic_dso.solvers.dual._kernels import EXP_FLOOR, chunk
from ergodic_dso.solvers.dual._tables import NEG, Tables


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


@dataclass
class Layout:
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
    hidx: Tensor  # (F*Tl*S*S,) flat index into (Tl, E+1, E+1) (torch matrix dual only)
    both: Tensor  # (Tl*E,) 1 where the constraint couples two free agents
    dead: Tensor  # (F*Tl, N) NEG on unusable particles, 0 elsewhere
    rowstep: Tensor  # (F*Tl,) local step of every local row
    arrays: dict = field(default_factory=dict)  # numpy views for the fused kernels


def make_layout(tb: Tables, live: Tensor) -> Layout:
    """The layout of the steps ``live (T,)`` (bool). (With ``tb.fused``: its index maps by
    one kernel, :func:`._fused.layout_maps`, the same values.)"""
    if tb.fused:
        return _fused_layout(tb, live)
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
    if E > 1 and not tb.fused:  # only the torch matrix dual needs it
        rowt = torch.arange(FTl, device=dev) % max(Tl, 1)
        pslot = torch.where(gcon < Tl * E, gcon % E, E)
        hidx = (
            (rowt[:, None, None] * (E + 1) + pslot[:, :, None]) * (E + 1) + pslot[:, None, :]
        ).reshape(-1)
    runs = _runs(blk.tolist()) if nbl else []
    return _assemble(tb, steps, rows, cons, blk, runs, bi, bj, bt, xk, xi, wk, wi, con_t, E,
                     flatpos, gsrc, gcon, hidx)  # fmt: skip


def _assemble(tb: Tables, steps, rows, cons, blk, runs, bi, bj, bt, xk, xi, wk, wi, con_t, E,
              flatpos, gsrc, gcon, hidx, extra=None) -> Layout:  # fmt: skip
    """The :class:`Layout` of the index maps (:func:`make_layout`'s, or the fused
    kernel's): the fields, weights and masks they select (``extra``: ``both, dead,
    rowstep, cx, mw`` made already)."""
    Tl, nbl = steps.numel(), blk.numel()
    dev = tb.lv.device
    if extra is None:
        both = torch.zeros(Tl * E, dtype=tb.wdt, device=dev)
        both[flatpos[:nbl]] = 1.0
        dead = (~tb.usable[rows]) * NEG
        rowstep = torch.arange(len(tb.free) * Tl, device=dev) % max(Tl, 1)
        cx, mw = tb.cx.index_select(0, xk), tb.mw.index_select(0, wk)
    else:
        both, dead, rowstep, cx, mw = extra
    return Layout(
        Tl=Tl,
        steps=steps,
        rows=rows,
        cons=cons,
        blk=blk,
        runs=runs,
        bi=bi,
        bj=bj,
        bt=bt,
        cx=cx,
        xi=xi,
        mw=mw,
        wi=wi,
        con_t=con_t,
        E=E,
        flatpos=flatpos,
        gsrc=gsrc,
        gcon=gcon,
        hidx=hidx,
        both=both,
        dead=dead,
        rowstep=rowstep,
    )


def _fused_layout(tb: Tables, live: Tensor) -> Layout:
    """:func:`make_layout` with the index maps from the fused kernel."""
    (steps, rows, cons, blk, bi, bj, bt, xk, xi, wk, wi, con_t, flatpos, gsrc, gcon, runs,
     E, extra) = _fused.layout_maps(tb, live, NEG)  # fmt: skip
    return _assemble(tb, steps, rows, cons, blk, runs, bi, bj, bt, xk, xi, wk, wi, con_t, E,
                     flatpos, gsrc, gcon, gcon.new_zeros(0), extra)  # fmt: skip


def pass_all(tb: Tables, W: Tensor) -> tuple[Tensor, Tensor]:
    """One pass over all the hot tables: ``c_b = tilde K_b w_j`` and ``d_b = tilde K_b^T
    w_i`` for ``W (k, F*T, N)`` (``k`` sets of weights); each chunk of tables is read once
    for all of them and for both products. Returns ``c, d (nh, k, N)``, working dtype.
    (:func:`pass_local`, or its fused twin with ``tb.fused``, on the layout of every hot
    block, in global rows.)"""
    blk = tb.hot
    n = blk.bt.numel()
    everything = SimpleNamespace(
        blk=torch.arange(n, device=W.device), bi=blk.bi, bj=blk.bj, runs=[(0, n, 0)]
    )
    return (_fused.pass_local if tb.fused else pass_local)(tb, everything, W)


def _runs(idx: list[int]) -> list[tuple[int, int, int]]:
    """Maximal runs of consecutive values in ascending ``idx``: ``(first, end, offset)``."""
    runs, start = [], 0
    for q in range(1, len(idx) + 1):
        if q == len(idx) or idx[q] != idx[q - 1] + 1:
            runs.append((idx[start], idx[q - 1] + 1, start))
            start = q
    return runs


def pass_local(
    tb: Tables,
    lay: Layout,
    W: Tensor,
    sel: Tensor | None = None,
    fill: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """A pass over the hot blocks of ``lay``: ``W (k, F*Tl, N)`` local weights; returns
    ``c, d (nbl, k, N)`` (see :func:`pass_all`), reading each table once. With ``sel (nbl,)``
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
    ch = chunk(N, tb.kdt)
    K = tb.hot.K
    for a, b, off in runs:
        for s0 in range(a, b, ch):
            e = min(b, s0 + ch)
            o, oe = off + s0 - a, off + e - a
            Kc = K[s0:e]
            torch.bmm(wj[o:oe], Kc.transpose(1, 2), out=c[o:oe])
            torch.bmm(wi[o:oe], Kc, out=d[o:oe])
    return c.to(tb.wdt), d.to(tb.wdt)


def cold_check(tb: Tables, W: Tensor, thr: float) -> tuple[Tensor, int]:
    """Overlaps of the cold blocks at ``W (F*T, N)``, exact where they may exceed ``thr``.

    Every cold block keeps reference weights ``w0_i, w0_j`` and its fields there, ``c0 =
    tilde K w0_j`` and ``d0 = tilde K^T w0_i``. With ``rho_j = max_m w_j,m / w0_j,m``,
    ``tilde K w_j <= rho_j c0`` entrywise, so ``s <= min(rho_j w_i . c0, rho_i d0 . w_j)``
    without reading the table. Only the blocks whose bound exceeds ``thr`` are rebuilt (from
    their coordinates) and evaluated exactly, which also renews their references. Returns
    ``(s, n)``: ``s (n_cold,)`` the exact overlap or its bound (at most ``thr``), ``n`` the
    number of tables built. (With ``tb.fused``: its fused twin.)
    """
    if tb.fused:
        return _fused.cold_check(tb, W, thr)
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
    wik, wjk = wi[idx].to(tb.kdt).unsqueeze(1), wj[idx].to(tb.kdt).unsqueeze(1)
    K = torch.bmm(tb.cold_xa[idx], tb.cold_ya[idx]).clamp_(min=EXP_FLOOR[tb.kdt]).exp_()
    c = torch.bmm(wjk, K.transpose(1, 2)).squeeze(1)
    d = torch.bmm(wik, K).squeeze(1)
    exact = (wik.squeeze(1) * c).sum(-1).to(tb.wdt)
    tb.cold_c0 = tb.cold_c0.index_copy(0, idx, c.to(tb.wdt))
    tb.cold_d0 = tb.cold_d0.index_copy(0, idx, d.to(tb.wdt))
    tb.cold_wi0 = tb.cold_wi0.index_copy(0, idx, wi[idx])
    tb.cold_wj0 = tb.cold_wj0.index_copy(0, idx, wj[idx])
    return ub.index_copy(0, idx, exact), idx.numel()


def values(tb: Tables, W: Tensor, c: Tensor) -> Tensor:
    """Constraint values ``s_e (C,)`` (hot blocks, fixed-partner blocks, walls) at
    ``W (F*T, N)``, with ``c (nh, N)`` the hot blocks' fields at ``W``."""
    return torch.cat([
        (W.index_select(0, tb.hot.bi) * c).sum(-1),
        (W.index_select(0, tb.xi) * tb.cx).sum(-1),
        (W.index_select(0, tb.wi) * tb.mw).sum(-1),
    ])  # fmt: skip


def values_local(lay: Layout, w: Tensor, c: Tensor) -> Tensor:
    """Values of the constraints of ``lay`` at its weights ``w (F*Tl, N)``, with ``c (nbl,
    N)`` the fields of its blocks."""
    return torch.cat([
        (w.index_select(0, lay.bi) * c).sum(-1),
        (w.index_select(0, lay.xi) * lay.cx).sum(-1),
        (w.index_select(0, lay.wi) * lay.mw).sum(-1),
    ])  # fmt: skip
