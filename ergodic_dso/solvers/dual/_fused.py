"""Fused CPU twins of the dual solver's hot functions (:mod:`ergodic_dso.solvers.dual`).

Each function here takes and returns what its torch twin does (named in its docstring) and
runs a numba kernel of :mod:`~ergodic_dso.solvers.dual._numba` on the CPU, one thread:
one sweep per block builds its exponent, its fast ``exp`` and both products; one pass reads
each table once for both products and every weight set; the subproblem's dual runs its
Newton steps without a tensor operation per step; the blocks' augmented coordinates are
one kernel with the tensor operations' roundings. :func:`tile_bounds` has no twin: it
bounds the cold blocks from grids over the clouds so that most of them are never built
(the torch path builds them all, and the two give the same iterates).
``tests/solvers/test_fused.py`` holds them to their twins.

numba is optional: :func:`kernels` is ``None`` without it, and the solver then uses the
torch functions (as it does on other devices, or with ``backend="torch"``).
"""

from __future__ import annotations

import math
from types import ModuleType

import numpy as np
import torch
from torch import Tensor

from ergodic_dso._compat import KERNEL_BACKENDS, kernel_module, optional_module
from ergodic_dso.solvers.dual._kernels import EXP_FLOOR
from ergodic_dso.solvers.dual._kernels import augmented as _augmented

BACKENDS = KERNEL_BACKENDS


def kernels() -> ModuleType | None:
    """The numba kernels, compiled (or loaded from numba's cache) on first use; ``None``
    where numba is not installed."""
    return optional_module("ergodic_dso.solvers.dual._numba")


def use_fused(backend: str, device: torch.device) -> bool:
    """Whether a solve on ``device`` with ``backend`` runs the fused kernels: ``"auto"``
    where numba is installed and the device is the CPU, ``"numba"`` always (a
    ``ValueError`` without numba or off the CPU), ``"torch"`` never."""
    return kernel_module(backend, device, kernels) is not None


def _np(t: Tensor) -> np.ndarray:
    return t.numpy()


def _view(cache: dict, key: str, t: Tensor) -> np.ndarray:
    """The numpy view of ``t``, kept in ``cache[key]`` while ``t`` is the same tensor
    (a view costs about a microsecond, as much as a small kernel's work)."""
    hit = cache.get(key)
    if hit is not None and hit[0] is t:
        return hit[1]
    a = t.contiguous().numpy()
    cache[key] = (t, a)
    return a


def _new(cache: dict, key: str, shape: tuple, dt: np.dtype) -> tuple[Tensor, np.ndarray]:
    """A fresh array and its tensor, registered in ``cache[key]``."""
    a = np.empty(shape, dtype=dt)
    t = torch.from_numpy(a)
    cache[key] = (t, a)
    return t, a


def scan(
    xa: Tensor, ya: Tensor, wi: Tensor, wj: Tensor, kdt: torch.dtype, table: Tensor | None
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`ergodic_dso.solvers.dual._kernels.scan` in one sweep per block (``xa (B, N,
    d+2)``, ``ya (B, d+2, N)``, ``wi, wj (B, k, N)``; returns ``s (B, k)``, ``c, d (B, k,
    N)``; the blocks into ``table (B, N, N)`` where given)."""
    B, N = xa.shape[0], xa.shape[1]
    k = wi.shape[1]
    dt = _NP[kdt]
    c, d, s = (np.empty(shape, dtype=dt) for shape in ((B, k, N), (B, k, N), (B, k)))
    store = table is not None
    out = _np(table) if store else np.empty((0, N, N), dtype=dt)
    kernels().build_blocks(
        _np(xa.transpose(1, 2).contiguous()), _np(ya.contiguous()), _floor(kdt),
        _np(wi.to(kdt).contiguous()), _np(wj.to(kdt).contiguous()), out, store, c, d, s,
    )  # fmt: skip
    return torch.from_numpy(s), torch.from_numpy(c), torch.from_numpy(d)


# the grids of the cold blocks' certified bounds (``_numba.tile_fields``): cells per side
# per sqrt(N), at most TILE_CELLS; the share the bounds are inflated by (far above the
# tables' rounding, about 1e-6 in float32); where the grids pay: clouds of at least
# TILE_MIN_PARTICLES (below, a grid's products cost what a table's few thousand entries
# do) and cold blocks of at least TILE_MIN_ENTRIES entries in all (below, the Python
# around the grids costs what they save)
TILE_PER_ROOT = 1.2
TILE_CELLS = 24
TILE_MARGIN = 1e-3
TILE_MIN_PARTICLES = 100
TILE_MIN_ENTRIES = 1 << 20


def tile_cells(N: int, blocks: int) -> int:
    """Cells per side of the grid over a cloud of ``N`` particles (``1.2 sqrt(N)``, at
    least 2, at most :data:`TILE_CELLS`) for ``blocks`` cold blocks; 0 where the grids do
    not pay (fewer than :data:`TILE_MIN_PARTICLES` particles or
    :data:`TILE_MIN_ENTRIES` entries in all)."""
    if N < TILE_MIN_PARTICLES or blocks * N * N < TILE_MIN_ENTRIES:
        return 0
    return max(2, min(TILE_CELLS, int(TILE_PER_ROOT * math.sqrt(N))))


def tile_bounds(
    XT: Tensor, lo: Tensor, hi: Tensor, Wc: Tensor, a: Tensor, b: Tensor, t: Tensor,
    var: Tensor, logc: Tensor, kdt: torch.dtype, cells: int,
) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """Upper bounds on blocks' overlaps and fields without their tables
    (``_numba.tile_fields``): ``XT (A, T, 2, N)``, ``lo, hi (A, T, 2)``, ``Wc (k, A, T,
    N)`` float64; block ``q`` pairs agent ``a[q]`` with ``b[q]`` at step ``t[q]`` (kernel
    ``exp(logc - |x - y|^2 / (2 var))``), each cloud on a grid of ``cells x cells`` (at
    least 1). Returns ``ub (B, k)`` (at each weight set) and
    ``c0, d0 (B, N)`` (``>= tilde K w_j`` and ``tilde K^T w_i`` at the last), float64, each
    at least the value the tables of dtype ``kdt`` would give."""
    B, k, N = a.numel(), Wc.shape[0], XT.shape[-1]
    ub = np.empty((B, k))
    c0 = np.empty((B, N))
    d0 = np.empty((B, N))
    kernels().tile_fields(
        _np(XT.contiguous()), _np(lo.contiguous()), _np(hi.contiguous()), _np(Wc.contiguous()),
        _np(a), _np(b), _np(t), _np(var.contiguous()), _np(logc.contiguous()), max(int(cells), 1),
        TILE_MARGIN, math.exp(EXP_FLOOR[kdt]), c0, d0, ub,
    )  # fmt: skip
    return torch.from_numpy(ub), torch.from_numpy(c0), torch.from_numpy(d0)


def boxes(XT: Tensor, usable: Tensor, big: float) -> tuple[Tensor, Tensor]:
    """The bounding boxes ``lo, hi (A, T, d)`` of the usable particles of ``XT (A, T, d,
    N)`` float64 (``big``, ``-big`` where none is), in one kernel (``_numba.boxes_into``)."""
    A, T, d, _ = XT.shape
    lo, hi = np.empty((A, T, d)), np.empty((A, T, d))
    kernels().boxes_into(_np(XT.contiguous()), _np(usable.contiguous()), float(big), lo, hi)
    return torch.from_numpy(lo), torch.from_numpy(hi)


def far_from_first(XT: Tensor, usable: Tensor, first_ok: Tensor, ic: Tensor, jc: Tensor,
                   tc: Tensor, big: float) -> Tensor:  # fmt: skip
    """Per candidate block ``q``, the largest squared distance from the usable particles of
    agent ``ic[q]`` at step ``tc[q]`` to agent ``jc[q]``'s first usable particle there,
    ``(M,)`` float64 (``-big`` where none is usable), in one kernel
    (``_numba.far_from_first``; the tensor operations' values to the bit)."""
    out = np.empty(ic.numel())
    kernels().far_from_first(_np(XT.contiguous()), _np(usable.contiguous()),
                             _np(first_ok.contiguous()), _np(ic), _np(jc), _np(tc), float(big),
                             out)  # fmt: skip
    return torch.from_numpy(out)


def moments(XT: Tensor, Ws: Tensor) -> list[tuple[Tensor, Tensor]]:
    """:func:`ergodic_dso.solvers.dual._tables._moments` of ``XT (A, T, d, N)`` under each
    weight set of ``Ws (k, A, T, N)`` (float64), in one kernel (``_numba.moments_into``)."""
    W = Ws.contiguous()
    K, A, T, _ = W.shape
    d = XT.shape[2]
    mu = np.empty((K, A, T, d))
    cov = np.empty((K, A, T, d, d))
    kernels().moments_into(_np(XT.contiguous()), _np(W), mu, cov)
    return [(torch.from_numpy(mu[k]), torch.from_numpy(cov[k])) for k in range(K)]


def candidate_blocks(
    XT: Tensor, usable: Tensor, first_ok: Tensor, lo: Tensor, hi: Tensor,
    mom: list[tuple[Tensor, Tensor]], pidx: Tensor, ia: Tensor, ja: Tensor, var: Tensor,
    logc: Tensor, logb: Tensor, thr: Tensor, big: float, hot: float,
) -> tuple[int, int, tuple[Tensor, ...], int]:  # fmt: skip
    """The candidate blocks of :func:`ergodic_dso.solvers.dual._tables._candidates` (its
    box, far-particle and exact tests, Gaussian estimates and order) in one kernel
    (``_numba.candidate_blocks``, the tensor operations' values and order): ``(bad, hit,
    (pair, a, b, t, var, logc, logb), n_hot)``, ``bad``/``hit`` the first block ``p * T +
    t`` put above its bound by the boxes / the particles (-1 where none)."""
    mu = torch.stack([m for m, _ in mom]).contiguous()
    cov = torch.stack([c for _, c in mom]).contiguous()
    bad, hit, *fields, n_hot = kernels().candidate_blocks(
        _np(XT.contiguous()), _np(usable.contiguous()), _np(first_ok.contiguous()),
        _np(lo.contiguous()), _np(hi.contiguous()), _np(mu), _np(cov), _np(pidx), _np(ia),
        _np(ja), _np(var.contiguous()), _np(logc.contiguous()), _np(logb.contiguous()),
        _np(thr.contiguous()), float(big), float(hot),
    )  # fmt: skip
    return int(bad), int(hit), tuple(torch.from_numpy(f) for f in fields), int(n_hot)


def gauss_estimates(mom: list[tuple[Tensor, Tensor]], ia: Tensor, ja: Tensor, var: Tensor,
                    logb: Tensor) -> Tensor:  # fmt: skip
    """The largest of :func:`ergodic_dso.solvers.dual._tables._gauss_overlap` over the
    moment sets ``mom`` for the pairs ``(ia, ja)`` of agents, ``(P, T)`` float64, in one
    kernel (``_numba.gauss_estimates``)."""
    mu = torch.stack([m for m, _ in mom]).contiguous()
    cov = torch.stack([c for _, c in mom]).contiguous()
    out = np.empty(tuple(var.shape))
    kernels().gauss_estimates(_np(mu), _np(cov), _np(ia), _np(ja), _np(var.contiguous()),
                              _np(logb.contiguous()), out)  # fmt: skip
    return torch.from_numpy(out)


def augmented(
    xc: Tensor, ia: Tensor, ja: Tensor, t: Tensor, mu: Tensor, var: Tensor, logc: Tensor,
    kdt: torch.dtype,
) -> tuple[Tensor, Tensor]:  # fmt: skip
    """:func:`ergodic_dso.solvers.dual._kernels.augmented` (the same values to the bit) in
    one kernel for planar particles (``_numba.augmented_into``), the tensor operations
    otherwise."""
    if xc.shape[2] != 2:
        return _augmented(xc, ia, ja, t, mu, var, logc, kdt)
    B, N = ia.numel(), xc.shape[3]
    xt = np.empty((B, 4, N), dtype=_NP[kdt])
    ya = np.empty((B, 4, N), dtype=_NP[kdt])
    kernels().augmented_into(
        _np(xc.contiguous()), _np(ia), _np(ja), _np(t), _np(mu.contiguous()),
        _np(var.contiguous()), _np(logc.contiguous()), xt, ya,
    )  # fmt: skip
    return torch.from_numpy(xt).transpose(1, 2), torch.from_numpy(ya)


def build(xa: Tensor, ya: Tensor, kdt: torch.dtype, out: Tensor) -> None:
    """The blocks ``exp(max(xa ya, floor))`` into ``out (B, N, N)`` (what
    :func:`~ergodic_dso.solvers.dual._tables.promote` does with ``bmm`` and ``exp``)."""
    B, N = xa.shape[0], xa.shape[1]
    none = torch.empty(B, 0, N, dtype=kdt)
    scan(xa, ya, none, none, kdt, out)


def pass_local(tb, lay, W: Tensor, sel: Tensor | None = None, fill=None) -> tuple[Tensor, Tensor]:
    """:func:`ergodic_dso.solvers.dual._passes.pass_local`: ``c, d (nbl, k, N)`` for ``W
    (k, rows, N)``, each table read once (``sel``/``fill`` as there)."""
    nbl, k, N = lay.blk.numel(), W.shape[0], tb.N
    if nbl == 0:
        z = W.new_zeros(0, k, N)
        return z, z
    kdt = tb.kdt
    if sel is None:
        c = np.empty((nbl, k, N), dtype=_NP[kdt])
        d = np.empty((nbl, k, N), dtype=_NP[kdt])
        sel = np.ones(nbl, dtype=np.bool_)
    else:
        c = _np(fill[0].to(kdt).contiguous()).copy()
        d = _np(fill[1].to(kdt).contiguous()).copy()
        sel = _np(sel)
    kernels().pass_blocks(
        _view(tb.arrays, "K", tb.hot.K), _np(lay.blk), _np(lay.bi), _np(lay.bj),
        _np(W.to(kdt).contiguous()), sel, c, d,
    )  # fmt: skip
    return torch.from_numpy(c).to(tb.wdt), torch.from_numpy(d).to(tb.wdt)


def dual_scalar(lay, g, base, r, lam, tau, dual_tol, max_newton) -> tuple[Tensor, Tensor, int]:
    """:func:`ergodic_dso.solvers.dual._newton.dual_scalar` (same arguments and results)."""
    dt = base.dtype
    lam = lam.clone()
    out = np.empty(tuple(base.shape), dtype=_NP[dt])
    steps = kernels().dual_scalar(
        _np(g.contiguous()), np.arange(g.shape[0]), _np(base.contiguous()),
        _np(r.contiguous()), _np(lam), _scalar(1.0 / (1.0 + tau), dt),
        _np(dual_tol.to(dt).contiguous()), int(max_newton), _REG_SCALAR[dt], int(lay.Tl), out,
    )  # fmt: skip
    return torch.from_numpy(out), lam, int(steps)


def dual_solve(lay, G, base, r, lam, tau, dual_tol, max_newton) -> tuple[Tensor, Tensor, int]:
    """:func:`ergodic_dso.solvers.dual._newton.dual_solve` (same arguments and results)."""
    dt = base.dtype
    FT, S, N = G.shape
    lam = lam.clone()
    out = np.empty((FT, N), dtype=_NP[dt])
    reg, tiny = _REG_MATRIX[dt]
    steps = kernels().dual_matrix(
        _np(G.contiguous()).reshape(FT * S, N), np.arange(FT * S).reshape(FT, S),
        _np(lay.gcon), _np(base.contiguous()), _np(r.contiguous()), _np(lam),
        _scalar(1.0 / (1.0 + tau), dt), _np(dual_tol.to(dt).contiguous()), int(max_newton),
        int(lay.Tl), int(lay.E), reg, tiny, out,
    )  # fmt: skip
    return torch.from_numpy(out), lam, int(steps)


_NP = {torch.float32: np.float32, torch.float64: np.float64}
_REG_SCALAR = {torch.float32: 1e-7, torch.float64: 1e-12}  # as _newton's
_REG_MATRIX = {torch.float32: (1e-6, 1e-6), torch.float64: (1e-10, 1e-13)}


def _floor(kdt: torch.dtype):
    return _scalar(EXP_FLOOR[kdt], kdt)


def _scalar(x: float, dt: torch.dtype):
    return np.float64(x) if dt == torch.float64 else np.float32(x)


# ------------------------------------------------------------ the loop's pieces, fused

_LAYOUT = ("blk", "bi", "bj", "bt", "xi", "cx", "wi", "mw", "con_t", "rowstep", "dead",
           "flatpos", "both", "gsrc", "gcon", "rows")  # fmt: skip


def _layout_arrays(lay) -> dict:
    """numpy views of the layout's index maps and fields (made once per layout)."""
    if not lay.arrays:
        lay.arrays.update({k: _np(getattr(lay, k).contiguous()) for k in _LAYOUT})
        lay.arrays["gsrc0"] = lay.arrays["gsrc"][:, 0].copy()
    return lay.arrays


def _state(st, *keys: str) -> list[np.ndarray]:
    return [_view(st.arrays, k, getattr(st, k)) for k in keys]


def subproblem(tb, lay, st, dual_tol: list[float], opts) -> tuple[Tensor, int]:
    """:func:`ergodic_dso.solvers.dual._loop._subproblem` with the per-step dual
    tolerances ``dual_tol`` given: the linearised subproblem's dual at the live steps'
    state ``st`` (``st.lam`` takes the new multipliers); ``log w' (F*Tl, N)`` and the
    Newton steps made."""
    a = _layout_arrays(lay)
    l, c, d, s, lam, lv = _state(st, "l", "c", "d", "s", "lam", "lv")
    Tl, E, tau, wdt = lay.Tl, lay.E, opts.tau, tb.wdt
    dt = _NP[wdt]
    fp = a["flatpos"]
    K = kernels()
    src, r, lamg, base = K.subproblem_inputs(
        c, d, a["cx"], a["mw"], s, lam, fp, a["both"], lv, l, float(tau), Tl * E
    )
    lt, out = _new(st.arrays, "lt", l.shape, dt)
    dtol = np.asarray(dual_tol, dtype=dt)
    ik = _scalar(1.0 / (1.0 + tau), wdt)
    if E == 1:
        steps = K.dual_scalar(
            src, a["gsrc0"], base, r, lamg, ik, dtol, opts.max_newton,
            _REG_SCALAR[wdt], Tl, out,
        )  # fmt: skip
    else:
        reg, tiny = _REG_MATRIX[wdt]
        steps = K.dual_matrix(
            src, a["gsrc"], a["gcon"], base, r, lamg, ik, dtol, opts.max_newton, Tl, E, reg,
            tiny, out,
        )  # fmt: skip
    st.lam, _ = _new(st.arrays, "lam", (fp.shape[0],), dt)
    st.arrays["lam"][1][:] = lamg[fp]
    return lt, int(steps)


def advance(tb, lay, st, lt: Tensor, keep: list[bool], opts, floor: float) -> None:
    """:func:`ergodic_dso.solvers.dual._loop._advance` (same arguments; updates ``st``): one
    pass at ``w'`` and ``w' - w``, the model step and the fields by linearity, in one
    kernel."""
    a = _layout_arrays(lay)
    l, w, c, d, s, lam, lv = _state(st, "l", "w", "c", "d", "s", "lam", "lv")
    has_prev = st.prev is not None
    if has_prev:
        keys = ("pw", "pc", "pd")
        pw, pc, pd = (_view(st.arrays, k, x) for k, x in zip(keys, st.prev, strict=True))
    else:
        pw, pc, pd = w[:0], c[:0], d[:0]
    new = _outputs(st, (("l", l), ("w", w), ("c", c), ("d", d), ("s", s), ("pw", w), ("pc", c),
                        ("pd", d)))  # fmt: skip
    kernels().advance(
        _view(tb.arrays, "K", tb.hot.K), a["blk"], a["bi"], a["bj"], a["bt"], a["xi"],
        a["cx"], a["wi"], a["mw"], a["con_t"], a["rowstep"], a["dead"],
        np.array(keep, dtype=np.bool_), _view(st.arrays, "lt", lt), l, w, c, d, s, lam, lv,
        pw, pc, pd, has_prev, bool(opts.accelerate), float(opts.rho), float(floor),
        len(tb.free), int(lay.Tl), *[x for _, x in new],
    )  # fmt: skip
    st.l, st.w, st.c, st.d, st.s = (t for t, _ in new[:5])
    st.prev = tuple(t for t, _ in new[5:])


def _outputs(st, like: tuple) -> list[tuple[Tensor, np.ndarray]]:
    """The outer step's output arrays: two sets per state, used in turn (a step reads the
    set the last one wrote and writes the other; nothing else keeps them: the loop copies
    what it keeps), each registered as the view of the tensor it becomes."""
    pool = st.arrays.setdefault("pool", [])
    if len(pool) < 2:
        pool.append([(torch.from_numpy(b), b) for b in
                     (np.empty(x.shape, dtype=x.dtype) for _, x in like)])  # fmt: skip
        out = pool[-1]
    else:
        out = pool[0] if st.arrays.get("turn", 1) else pool[1]
    st.arrays["turn"] = 0 if st.arrays.get("turn", 1) else 1
    for (k, _), pair in zip(like, out, strict=True):
        st.arrays[k] = pair
    return out


def step_stats(lay, st, lt: Tensor, tau: float) -> tuple[list, list, list]:
    """:func:`ergodic_dso.solvers.dual._loop._step_stats` (same arguments and results)."""
    a = _layout_arrays(lay)
    l, w, lv, s = _state(st, "l", "w", "lv", "s")
    out = kernels().step_stats(
        _view(st.arrays, "lt", lt), l, w, lv, s, a["con_t"], l.shape[0] // max(lay.Tl, 1),
        int(lay.Tl), float(tau),
    )  # fmt: skip
    return out.tolist()


def cold_check(tb, W: Tensor, thr: float) -> tuple[Tensor, int]:
    """:func:`ergodic_dso.solvers.dual._passes.cold_check` (same arguments and results;
    ``tb``'s references of the rebuilt blocks are updated in place) in one kernel
    (``_numba.cold_check``): the bounds, and the blocks above ``thr`` rebuilt by the fused
    sweep."""
    blk = tb.cold
    if blk.bt.numel() == 0:
        return W.new_zeros(0), 0
    ub = np.empty(blk.bt.numel(), dtype=_NP[tb.wdt])
    built = kernels().cold_check(
        _np(W.contiguous()), *_cold_arrays(tb), _scalar(thr, tb.wdt), *_cold_coordinates(tb),
        _floor(tb.kdt), ub,
    )  # fmt: skip
    return torch.from_numpy(ub), int(built)


def _cold_arrays(tb) -> list[np.ndarray]:
    """numpy views of the cold blocks' rows, references and flags (``bi, bj, c0, d0, wi0,
    wj0, alive``), which the check updates in place."""
    v = tb.arrays
    return [
        _view(v, "cold_bi", tb.cold.bi), _view(v, "cold_bj", tb.cold.bj),
        _view(v, "cold_c0", tb.cold_c0), _view(v, "cold_d0", tb.cold_d0),
        _view(v, "cold_wi0", tb.cold_wi0), _view(v, "cold_wj0", tb.cold_wj0),
        _view(v, "cold_alive", tb.cold_alive),
    ]  # fmt: skip


def _cold_coordinates(tb) -> tuple[np.ndarray, np.ndarray]:
    """The cold blocks' augmented coordinates as the sweep reads them, ``xt, ya (n, D,
    N)`` (made once per tables: ``tb.cold_xa`` is the transposed view of ``xt``)."""
    hit = tb.arrays.get("cold_xt")
    if hit is None or hit[0] is not tb.cold_xa:
        xt = _np(tb.cold_xa.transpose(1, 2).contiguous())
        tb.arrays["cold_xt"] = (tb.cold_xa, xt)
    return tb.arrays["cold_xt"][1], _view(tb.arrays, "cold_ya", tb.cold_ya)


def local_state(tb, lay, full) -> tuple[dict, dict]:
    """The live steps' state for the compiled run (``_numba.local_state``, the same values
    as the tensor gathers of ``_loop._enter``), straight into the run's buffers: returns
    the local tensors ``l, w, c, d, s, lam, lv`` and ``prev`` (views of the buffers) and
    the ``arrays`` of the local state, which hold the buffers (``"segment"``, as
    :func:`segment` reads them)."""
    has_prev = full.prev is not None
    pw, pc, pd = (_np(x.contiguous()) for x in full.prev) if has_prev else (
        np.zeros((0, tb.N), dtype=_NP[tb.wdt]),) * 3  # fmt: skip
    L, Wt, C, Dd, S, PW, PC, PD, lam, lv, lt, fw = kernels().local_state(
        _np(lay.rows), _np(lay.blk), _np(lay.cons), _np(full.l.contiguous()),
        _np(full.w.contiguous()), _np(full.c.contiguous()), _np(full.d.contiguous()),
        _np(full.s.contiguous()), _np(full.lam.contiguous()), _np(tb.lv.contiguous()), pw, pc,
        pd, has_prev,
    )  # fmt: skip
    seg = {"l": L, "w": Wt, "c": C, "d": Dd, "s": S, "pw": PW, "pc": PC, "pd": PD, "cur": 0,
           "has_prev": has_prev, "lam": lam, "lt": lt, "lsteps": _np(lay.steps), "fw": fw,
           "s_cold": np.empty(tb.cold.bt.numel(), dtype=_NP[tb.wdt])}  # fmt: skip
    out = {k: torch.from_numpy(seg[k][0]) for k in _SEGMENT_STATE}
    out["lam"], out["lv"] = torch.from_numpy(lam), torch.from_numpy(lv)
    out["prev"] = tuple(torch.from_numpy(seg[k][0]) for k in ("pw", "pc", "pd")) if has_prev \
        else None  # fmt: skip
    arrays = {"segment": seg, "lv": (out["lv"], lv)}
    return out, arrays


def leave_local(lay, full, st) -> None:
    """``_loop._leave`` in one kernel (``_numba.leave_local``): the local state ``st`` of
    ``lay`` written into ``full``'s tensors in place (the previous step: 0 outside the
    layout; ``full.prev`` allocated where it is ``None``)."""
    has_prev = st.prev is not None
    if has_prev and full.prev is None:
        full.prev = (torch.zeros_like(full.w), torch.zeros_like(full.c), torch.zeros_like(full.d))
    if not has_prev:
        full.prev = None
    empty = np.zeros((0, full.w.shape[1]), dtype=_NP[full.w.dtype])
    prev = [_np(x) for x in full.prev] if has_prev else [empty] * 3
    local = [_np(x.contiguous()) for x in st.prev] if has_prev else [empty] * 3
    kernels().leave_local(
        _np(lay.rows), _np(lay.blk), _np(lay.cons), _np(full.l), _np(full.w), _np(full.c),
        _np(full.d), _np(full.s), _np(full.lam), *prev, _np(st.l.contiguous()),
        _np(st.w.contiguous()), _np(st.c.contiguous()), _np(st.d.contiguous()),
        _np(st.s.contiguous()), _np(st.lam.contiguous()), *local, has_prev,
    )  # fmt: skip


_SEGMENT_STATE = ("l", "w", "c", "d", "s")
#: Table entries the passes of one compiled run may read before it pauses (returns to the
#: loop, which calls it again): 2^30, well under a second of passes on one core, so that a
#: large solve takes Ctrl-C and updates its progress bar (Python handles signals only
#: between calls); more than the benchmark's problems read in a run.
PAUSE_ENTRIES = 1 << 30


def segment(tb, lay, st, run, opts, it: int, tail: bool, rest_viol: float, rest_obj: float,
            floor: float):  # fmt: skip
    """:func:`ergodic_dso.solvers.dual._loop._segment` (same arguments, results and
    updates of ``st`` and ``run``) as one compiled run (``_numba.run_segment``): the
    iterations on a layout until the loop has something to do. The live steps' state is in
    two buffers kept in ``st.arrays`` (:func:`local_state` fills them when the loop enters
    the layout; each pass writes the other one); ``st``'s tensors are views of the current
    one when it returns. A check of the cold blocks is made
    in the run (:func:`cold_check`'s kernel: bounds and exact overlaps into ``tb.s_cold``,
    the tables it rebuilt counted in ``run.cold_reads``); the run returns after it only
    where blocks are to be promoted (``Event.PROMOTE``), which the loop does. The run
    pauses once its passes have read about :data:`PAUSE_ENTRIES` table entries (at least
    one iteration). The event is returned as its code (``_loop.Event``'s value)."""
    a = _layout_arrays(lay)
    seg = st.arrays["segment"]  # the layout's buffers (:func:`local_state`)
    wdt = tb.wdt
    steps = run.steps
    rules = run.rules
    reg, tiny = _REG_MATRIX[wdt]
    per_pass = max(lay.blk.numel() * tb.N * tb.N, 1)  # the entries one pass reads
    pause_at = it + max(1, PAUSE_ENTRIES // per_pass)
    event, it, cur, has_prev, since, n_pass, inner, last, checked, built = kernels().run_segment(
        _view(tb.arrays, "K", tb.hot.K), a["blk"], a["bi"], a["bj"], a["bt"], a["xi"],
        a["cx"], a["wi"], a["mw"], a["con_t"], a["rowstep"], a["dead"], a["flatpos"],
        a["both"], a["gsrc"], a["gsrc0"], a["gcon"], int(lay.E), len(tb.free), int(lay.Tl),
        seg["lsteps"], seg["l"], seg["w"], seg["c"], seg["d"], seg["s"], seg["pw"],
        seg["pc"], seg["pd"], seg["cur"], seg["has_prev"], seg["lam"], _view(st.arrays,
        "lv", st.lv), seg["lt"], steps.vprev, steps.stall, steps.stuck, run.live,
        float(opts.tol), float(opts.gtol), float(opts.tau), float(opts.rho),
        bool(opts.accelerate), int(opts.max_newton), float(floor), _REG_SCALAR[wdt], reg,
        tiny, int(it), bool(tail), int(opts.max_iter), int(pause_at), int(run.since_check),
        int(rules.check_every), bool(tb.cold.bt.numel()), int(run.n_pass), float(rest_viol),
        bool(np.isfinite(rest_obj)), float(rules.shrink), int(rules.shrink_min),
        int(rules.stall), float(rules.dual_rel), float(rules.gtol_floor),
        float(rules.dual_floor), float(rules.stalled), float(rules.diverge), run.rec, run.rec_kl,
        seg["fw"], a["rows"], *_cold_arrays(tb), _scalar(rules.promote, wdt), seg["s_cold"],
        *_cold_coordinates(tb), _floor(tb.kdt),
    )  # fmt: skip
    if checked:  # a check made in the run: its bounds and exact overlaps
        tb.s_cold = torch.from_numpy(seg["s_cold"].copy())
    run.cold_reads += built
    seg["cur"], seg["has_prev"] = cur, has_prev
    run.since_check, run.n_pass, run.inner = since, n_pass, run.inner + inner
    for k in _SEGMENT_STATE:
        setattr(st, k, torch.from_numpy(seg[k][cur]))
    st.prev = (tuple(torch.from_numpy(seg[k][cur]) for k in ("pw", "pc", "pd"))
               if has_prev else None)  # fmt: skip
    st.lam = torch.from_numpy(seg["lam"])
    st.lt = torch.from_numpy(seg["lt"])
    return event, it, last


def layout_maps(tb, live: Tensor, neg: float) -> tuple:
    """The integer maps of :func:`ergodic_dso.solvers.dual._passes.make_layout` for the
    ``live (T,)`` steps in one kernel (``_numba.layout_all``): ``steps, rows, cons, blk,
    bi, bj, bt, xk, xi, wk, wi, con_t, flatpos, gsrc, gcon`` as tensors, the runs of
    consecutive blocks as a list, ``E``, and the masks and fields of ``_passes._assemble``
    (``both, dead, rowstep, cx, mw``; ``dead`` is ``neg`` on unusable particles), the
    tensor operations' values, dtypes and signs."""
    v = tb.arrays
    *maps, runs, E, both, dead, rowstep, cx, mw = kernels().layout_all(
        _np(live.contiguous()), len(tb.free), _view(v, "hot_bt", tb.hot.bt),
        _view(v, "hot_bi", tb.hot.bi), _view(v, "hot_bj", tb.hot.bj), _view(v, "xt", tb.xt),
        _view(v, "xi", tb.xi), _view(v, "wt", tb.wt), _view(v, "wi", tb.wi),
        _view(v, "usable", tb.usable), _view(v, "cx", tb.cx), _view(v, "mw", tb.mw),
        np.float32(neg), np.empty(0, dtype=_NP[tb.wdt]),
    )  # fmt: skip
    extra = tuple(torch.from_numpy(x) for x in (both, dead, rowstep, cx, mw))
    return (*(torch.from_numpy(m) for m in maps), [tuple(r) for r in runs.tolist()], int(E),
            extra)  # fmt: skip
